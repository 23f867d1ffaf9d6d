//! Rate–distortion curves (`p2v rd`): tokens against exact point-to-surface error, every method
//! decoded at one common resolution, so that a pyramid is compared with uniform tokens lifted
//! to the same grid rather than with uniform tokens decoded on their own coarser one.
//!
//! Per mesh: `pivot-R` for each uniform resolution, the budgeted pyramid at each budget and,
//! optionally, the pyramid of the paper's shares, each encoded, decoded at
//! [`RdOptions::decode_res`] (normalized frame) and scored with the mean p2s of both
//! directions (as `p2v eval`). Between the uniform curve and each pyramid curve: the signed
//! area in the log₁₀ tokens × log₁₀ p2s plane over the token range both cover, and the
//! geometric-mean p2s ratio it stands for ([`Gap`]).
//!
//! Cost: one encode, one decode at the common resolution and one metric comparison per point
//! (on spot at 512, about 5 s a point on two cores), points one after another.

use p2v_core::encode::rd::Budget;
use p2v_core::eval::metrics::{MetricOptions, compare_meshes};
use p2v_core::geom::normalize::DEFAULT_MARGIN;
use p2v_core::{
    DecodeOptions, EncodeOptions, Error, Normalization, Preset, Result, Stages, TriMesh,
    decode::decode_with, encode::encode_with,
};
use serde::Serialize;

use crate::scores::Scores;

/// What [`rd_curves`] measures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RdOptions {
    /// Resolutions of the uniform curve (`pivot-R`), each dividing `decode_res`.
    pub uniform: Vec<u32>,
    /// Levels of the pyramids, ascending, the finest `decode_res`.
    pub levels: Vec<u32>,
    /// Budgets of the budgeted pyramid's curve.
    pub budgets: Vec<Budget>,
    /// Share sets of the pyramid by score and shares (the paper's `pyramid-512-paper` is
    /// `0.85,0.10,0.05`), one point each.
    pub shares: Vec<Vec<f64>>,
    /// The common decode resolution.
    pub decode_res: u32,
    /// The metrics' sampling.
    pub metrics: MetricOptions,
}

impl Default for RdOptions {
    fn default() -> Self {
        RdOptions {
            uniform: vec![128, 256, 512],
            levels: vec![128, 256, 512],
            budgets: [0.1, 0.15, 0.2, 0.3].map(Budget::Share).to_vec(),
            shares: vec![vec![0.85, 0.10, 0.05]],
            decode_res: 512,
            metrics: MetricOptions::default(),
        }
    }
}

impl RdOptions {
    /// Rejects empty curves, resolutions that do not divide the decode resolution, a pyramid
    /// whose finest level is not the decode resolution, and invalid budgets or shares.
    pub fn validate(&self) -> Result<()> {
        self.metrics.validate()?;
        if self.uniform.is_empty() || (self.budgets.is_empty() && self.shares.is_empty()) {
            return Err(Error::options(
                "a rate-distortion view needs uniform resolutions and pyramid budgets or shares",
            ));
        }
        for &r in &self.uniform {
            Preset::Pivot { res: r }.validate()?;
            if !self.decode_res.is_multiple_of(r) {
                return Err(Error::options(format!(
                    "uniform resolution {r} does not divide the decode resolution {}",
                    self.decode_res
                )));
            }
        }
        if self.levels.last() != Some(&self.decode_res) {
            return Err(Error::options(format!(
                "the pyramid's finest level ({:?}) must be the decode resolution {}",
                self.levels.last(),
                self.decode_res
            )));
        }
        for p in self.presets().into_iter().skip(self.uniform.len()) {
            p.1.validate()?;
        }
        Ok(())
    }

    /// Every point's method and preset: uniform first, then budgeted, then shares.
    fn presets(&self) -> Vec<(Method, Preset)> {
        let uniform = self.uniform.iter().map(|&res| (Method::Uniform, Preset::Pivot { res }));
        let budgeted = self.budgets.iter().map(|&budget| {
            (Method::Budgeted, Preset::Budgeted { levels: self.levels.clone(), budget })
        });
        let shares = self.shares.iter().map(|ratios| {
            (
                Method::Shares,
                Preset::Pyramid { levels: self.levels.clone(), ratios: ratios.clone() },
            )
        });
        uniform.chain(budgeted).chain(shares).collect()
    }
}

/// A curve of the view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// `pivot-R` tokens lifted to the decode resolution.
    Uniform,
    /// The pyramid with a token budget (`encode::rd`).
    Budgeted,
    /// The pyramid by score and fixed shares.
    Shares,
}

impl Method {
    /// The name in files and legends.
    pub fn label(&self) -> &'static str {
        match self {
            Method::Uniform => "uniform",
            Method::Budgeted => "pyramid-budget",
            Method::Shares => "pyramid-shares",
        }
    }
}

/// One encode–decode of a curve.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RdPoint {
    /// The curve.
    pub method: Method,
    /// What varies along the curve: `pivot-256`, a budget (`0.15`), shares (`0.85/0.1/0.05`).
    pub setting: String,
    /// Tokens.
    pub tokens: usize,
    /// Mean exact point-to-surface distance ×10³, the average of both directions.
    pub p2s_e3: f64,
    /// Whether the decoded mesh is closed (no boundary or non-manifold edges).
    pub watertight: bool,
    /// Seconds of the encode.
    pub encode_seconds: f64,
}

/// Between the uniform curve and another, over the tokens both cover (log₁₀ axes).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Gap {
    /// The other curve.
    pub method: Method,
    /// `∫ (log₁₀ p2s_uniform − log₁₀ p2s_other) d log₁₀ tokens`, decades²: positive where the
    /// other curve lies below the uniform one (less error for as many tokens).
    pub area: f64,
    /// The width of the range both cover, decades of tokens (0 where they do not overlap).
    pub width: f64,
    /// `10^(−area / width)`: the other curve's p2s over the uniform one's, geometric mean
    /// over that range (below 1 is better); 1 where the range is empty.
    pub mean_ratio: f64,
}

/// A mesh's curves.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RdCurves {
    /// The mesh's name.
    pub mesh: String,
    /// Every point, in the order of [`RdOptions`]' methods.
    pub points: Vec<RdPoint>,
    /// The gap of each curve with two points or more against the uniform curve.
    pub gaps: Vec<Gap>,
}

/// The curves of `mesh` (clean, input frame) named `name` (module docs).
pub fn rd_curves(name: &str, mesh: &TriMesh, opts: &RdOptions) -> Result<RdCurves> {
    opts.validate()?;
    let unit = Normalization::fit(mesh, DEFAULT_MARGIN)?.apply(mesh);
    let mut points = Vec::new();
    for (method, preset) in opts.presets() {
        let setting = match &preset {
            Preset::Budgeted { budget, .. } => budget.to_string(),
            Preset::Pyramid { ratios, .. } => {
                ratios.iter().map(f64::to_string).collect::<Vec<_>>().join("/")
            }
            p => p.name(),
        };
        let eopts = EncodeOptions { preset, ..EncodeOptions::default() };
        let t = std::time::Instant::now();
        let tokens = encode_with(mesh, &eopts, None, &mut Stages::default())?.tokens;
        let encode_seconds = t.elapsed().as_secs_f64();
        let dopts =
            DecodeOptions { res: Some(opts.decode_res), normalized: true, ..Default::default() };
        let decoded = decode_with(&tokens, &dopts, &mut Stages::default())?.mesh;
        let scores = Scores::from_comparison(&compare_meshes(&unit, &decoded, &opts.metrics)?);
        points.push(RdPoint {
            method,
            setting,
            tokens: tokens.len(),
            p2s_e3: scores.p2s_mean_e3,
            watertight: decoded.topology().is_watertight(),
            encode_seconds,
        });
    }
    let curve = |m: Method| -> Vec<(f64, f64)> {
        let mut c: Vec<(f64, f64)> = points
            .iter()
            .filter(|p| p.method == m && p.tokens > 0 && p.p2s_e3 > 0.0)
            .map(|p| ((p.tokens as f64).log10(), p.p2s_e3.log10()))
            .collect();
        c.sort_by(|a, b| a.0.total_cmp(&b.0));
        c
    };
    let uniform = curve(Method::Uniform);
    let gaps = [Method::Budgeted, Method::Shares]
        .into_iter()
        .filter_map(|m| {
            let other = curve(m);
            (other.len() >= 2).then(|| gap(m, &uniform, &other))
        })
        .collect();
    Ok(RdCurves { mesh: name.to_string(), points, gaps })
}

/// The piecewise-linear value of `curve` (sorted by x) at `x` inside its range.
fn at(curve: &[(f64, f64)], x: f64) -> f64 {
    let i = curve.partition_point(|p| p.0 < x).clamp(1, curve.len() - 1);
    let ((x0, y0), (x1, y1)) = (curve[i - 1], curve[i]);
    if x1 > x0 { y0 + (y1 - y0) * (x - x0) / (x1 - x0) } else { y0 }
}

/// The [`Gap`] of `other` against `uniform` (both log₁₀ curves sorted by x): the trapezoid
/// rule on the breakpoints of both inside their common range, exact for piecewise-linear
/// curves.
fn gap(method: Method, uniform: &[(f64, f64)], other: &[(f64, f64)]) -> Gap {
    let empty = Gap { method, area: 0.0, width: 0.0, mean_ratio: 1.0 };
    if uniform.len() < 2 || other.len() < 2 {
        return empty;
    }
    let lo = uniform[0].0.max(other[0].0);
    let hi = uniform[uniform.len() - 1].0.min(other[other.len() - 1].0);
    if hi <= lo {
        return empty;
    }
    let mut xs: Vec<f64> = uniform
        .iter()
        .chain(other)
        .map(|p| p.0)
        .filter(|&x| x > lo && x < hi)
        .chain([lo, hi])
        .collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    let d = |x: f64| at(uniform, x) - at(other, x);
    let area: f64 = xs.windows(2).map(|w| 0.5 * (d(w[0]) + d(w[1])) * (w[1] - w[0])).sum();
    let width = hi - lo;
    Gap { method, area, width, mean_ratio: 10f64.powf(-area / width) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Float tolerance of the closed-form areas.
    const TOL: f64 = 1e-12;

    #[test]
    fn the_gap_of_a_curve_below_by_a_constant_factor_is_that_factor() {
        // Uniform: p2s = 1/tokens; the other: half of it, over a narrower range.
        let uniform: Vec<(f64, f64)> = (3..=6).map(|x| (f64::from(x), -f64::from(x))).collect();
        let other = [(3.5, -3.5 - 2f64.log10()), (5.0, -5.0 - 2f64.log10())];
        let g = gap(Method::Budgeted, &uniform, &other);
        assert!((g.width - 1.5).abs() < TOL, "{g:?}");
        assert!((g.area - 1.5 * 2f64.log10()).abs() < TOL, "{g:?}");
        assert!((g.mean_ratio - 0.5).abs() < TOL, "{g:?}");
    }

    #[test]
    fn curves_that_cross_or_miss_each_other_give_a_signed_or_empty_gap() {
        let uniform = [(0.0, 0.0), (2.0, 0.0)];
        // From 1 decade above to 1 below: the areas cancel.
        let crossing = [(0.0, 1.0), (2.0, -1.0)];
        assert!(gap(Method::Budgeted, &uniform, &crossing).area.abs() < TOL);
        let above = [(0.0, 1.0), (2.0, 1.0)];
        let g = gap(Method::Budgeted, &uniform, &above);
        assert!((g.area + 2.0).abs() < TOL && (g.mean_ratio - 10.0).abs() < 1e-9, "{g:?}");
        let apart = [(3.0, 0.0), (4.0, 0.0)];
        assert_eq!(gap(Method::Budgeted, &uniform, &apart).width, 0.0);
    }

    #[test]
    fn options_that_cannot_be_compared_are_refused() {
        let bad = [
            RdOptions { uniform: vec![], ..RdOptions::default() },
            RdOptions { uniform: vec![96], ..RdOptions::default() },
            RdOptions { levels: vec![128, 256], ..RdOptions::default() },
            RdOptions { budgets: vec![Budget::Share(0.0)], ..RdOptions::default() },
            RdOptions { shares: vec![vec![0.5, 0.6, 0.1]], ..RdOptions::default() },
            RdOptions { budgets: vec![], shares: vec![], ..RdOptions::default() },
        ];
        for o in bad {
            assert!(o.validate().is_err(), "{o:?}");
        }
        assert!(RdOptions::default().validate().is_ok());
    }
}
