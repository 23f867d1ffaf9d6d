//! Nearest-neighbour distances between point sets, and the Chamfer distance and F-score built
//! from them (SPEC §6).

use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::Serialize;

use crate::error::{Error, Result};

/// Values summed together in one parallel task before the partial sums are added in order:
/// fixed, so that the rounding of every sum, and hence every metric, does not depend on the
/// number of threads.
const SUM_CHUNK: usize = 4096;

/// Chamfer distances between two point sets, raw (not ×10³: reports multiply by 10³ and say so).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Chamfer {
    /// ½ (mean NN distance A→B + mean NN distance B→A), Euclidean, in the points' units.
    pub l1: f64,
    /// The same with squared distances, in squared units.
    pub l2: f64,
}

/// Precision, recall and F-score of a candidate point set against a reference at one threshold.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FScore {
    /// The distance threshold τ, in the points' units.
    pub tau: f64,
    /// Share of candidate points whose nearest reference point is closer than τ.
    pub precision: f64,
    /// Share of reference points whose nearest candidate point is closer than τ.
    pub recall: f64,
    /// The harmonic mean `2PR / (P + R)`; 0 when both are 0.
    pub f: f64,
}

/// Squared Euclidean nearest-neighbour distances in both directions between a reference and a
/// candidate point set, from which [`Chamfer`] and every [`FScore`] are computed without
/// querying again.
#[derive(Debug, Clone, PartialEq)]
pub struct NnDistances {
    /// For each reference point, the squared distance to its nearest candidate point.
    pub ref_to_cand: Vec<f32>,
    /// For each candidate point, the squared distance to its nearest reference point.
    pub cand_to_ref: Vec<f32>,
}

impl NnDistances {
    /// Both directions' nearest-neighbour distances, exact (kd-trees, no approximation).
    ///
    /// Cost `O((n + m) log(n + m))` for `n` and `m` points: one kd-tree per set and one
    /// parallel query per point. Deterministic. Fails when either set is empty.
    pub fn compute(reference: &[Vec3], candidate: &[Vec3]) -> Result<Self> {
        let (ref_to_cand, cand_to_ref) =
            rayon::join(|| nn_dist_sq(candidate, reference), || nn_dist_sq(reference, candidate));
        Ok(NnDistances { ref_to_cand: ref_to_cand?, cand_to_ref: cand_to_ref? })
    }

    /// The Chamfer distances (symmetric in the two sets). Cost `O(n + m)`.
    pub fn chamfer(&self) -> Chamfer {
        let mean = |d: &[f32], f: fn(f64) -> f64| ordered_sum(d, f) / d.len() as f64;
        Chamfer {
            l1: 0.5 * (mean(&self.ref_to_cand, f64::sqrt) + mean(&self.cand_to_ref, f64::sqrt)),
            l2: 0.5 * (mean(&self.ref_to_cand, |d| d) + mean(&self.cand_to_ref, |d| d)),
        }
    }

    /// Precision, recall and F-score at threshold `tau` (strictly closer than `tau` counts).
    /// Cost `O(n + m)`.
    pub fn fscore(&self, tau: f64) -> FScore {
        let share = |d: &[f32]| {
            d.iter().filter(|&&d| f64::from(d).sqrt() < tau).count() as f64 / d.len() as f64
        };
        let (precision, recall) = (share(&self.cand_to_ref), share(&self.ref_to_cand));
        let sum = precision + recall;
        let f = if sum > 0.0 { 2.0 * precision * recall / sum } else { 0.0 };
        FScore { tau, precision, recall, f }
    }
}

/// The Chamfer distances between `a` and `b` (see [`Chamfer`]; SPEC §6 convention).
///
/// Raw values in the points' frame (the normalized frame for reports, which show them ×10³).
/// Cost as [`NnDistances::compute`]; use that directly to get F-scores from the same queries.
pub fn chamfer(a: &[Vec3], b: &[Vec3]) -> Result<Chamfer> {
    Ok(NnDistances::compute(a, b)?.chamfer())
}

/// For each of `queries`, the squared Euclidean distance to the nearest of `targets`.
///
/// Exact; parallel over queries, deterministic. Cost `O((m + q) log m)`. Fails when `targets`
/// is empty or has more than `u32::MAX` points.
pub fn nn_dist_sq(targets: &[Vec3], queries: &[Vec3]) -> Result<Vec<f32>> {
    if targets.is_empty() {
        return Err(Error::options("nearest-neighbour query against an empty point set"));
    }
    let coords: Vec<[f32; 3]> = targets.iter().map(|p| p.to_array()).collect();
    let tree = ImmutableKdTree::<f32, 3>::new_from_slice(&coords)
        .map_err(|e| Error::options(format!("cannot index {} points: {e}", targets.len())))?;
    Ok(queries
        .par_iter()
        .map(|q| {
            tree.query(&q.to_array()).nearest_one::<SquaredEuclidean<f32>>().execute().distance
        })
        .collect())
}

/// `Σ f(x)` in f64, summed per fixed-size chunk in order and then over the chunks in order, so
/// that the result is the same on any number of threads.
pub(crate) fn ordered_sum(xs: &[f32], f: impl Fn(f64) -> f64 + Sync) -> f64 {
    let partial: Vec<f64> =
        xs.par_chunks(SUM_CHUNK).map(|c| c.iter().map(|&x| f(f64::from(x))).sum()).collect();
    partial.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64Mcg;

    /// Relative tolerance between kd-tree and brute-force results: both compute squared
    /// distances in f32, possibly adding the axes in another order (a few ulps), and the means
    /// add 500 such values in f64.
    const REL_TOL: f64 = 1e-6;

    fn random_points(n: usize, seed: u64) -> Vec<Vec3> {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        (0..n).map(|_| Vec3::from_array(rng.random::<[f32; 3]>()) - 0.5).collect()
    }

    fn brute_dist_sq(targets: &[Vec3], queries: &[Vec3]) -> Vec<f32> {
        queries
            .iter()
            .map(|q| targets.iter().map(|t| q.distance_squared(*t)).fold(f32::INFINITY, f32::min))
            .collect()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= REL_TOL * a.abs().max(b.abs())
    }

    #[test]
    fn matches_brute_force() {
        let (r, c) = (random_points(300, 1), random_points(500, 2));
        let nn = NnDistances::compute(&r, &c).expect("non-empty sets");
        let (r2c, c2r) = (brute_dist_sq(&c, &r), brute_dist_sq(&r, &c));
        for (got, want) in nn.ref_to_cand.iter().zip(&r2c).chain(nn.cand_to_ref.iter().zip(&c2r)) {
            assert!(close(f64::from(*got), f64::from(*want)), "{got} vs {want}");
        }

        let mean = |d: &[f32], f: fn(f64) -> f64| {
            d.iter().map(|&x| f(f64::from(x))).sum::<f64>() / d.len() as f64
        };
        let ch = nn.chamfer();
        let l1 = 0.5 * (mean(&r2c, f64::sqrt) + mean(&c2r, f64::sqrt));
        let l2 = 0.5 * (mean(&r2c, |x| x) + mean(&c2r, |x| x));
        assert!(close(ch.l1, l1) && close(ch.l2, l2), "{ch:?} vs {l1} {l2}");
        assert_eq!(chamfer(&r, &c).expect("non-empty sets"), ch);

        // Sparse random sets: thresholds around their NN spacing give fractional shares.
        for tau in [0.03, 0.06, 0.1] {
            let share = |d: &[f32]| {
                d.iter().filter(|&&x| f64::from(x).sqrt() < tau).count() as f64 / d.len() as f64
            };
            let (p, rc) = (share(&c2r), share(&r2c));
            let fs = nn.fscore(tau);
            assert!(fs.precision > 0.0 && fs.precision < 1.0, "{fs:?}");
            assert_eq!((fs.precision, fs.recall), (p, rc));
            assert!(close(fs.f, 2.0 * p * rc / (p + rc)));
        }
    }

    #[test]
    fn identical_sets_and_shifted_grids() {
        let grid: Vec<Vec3> = (0..400)
            .map(|i| Vec3::new((i % 20) as f32 * 0.05, (i / 20) as f32 * 0.05, 0.0))
            .collect();
        let same = NnDistances::compute(&grid, &grid).expect("non-empty sets");
        assert_eq!(same.chamfer(), Chamfer { l1: 0.0, l2: 0.0 });
        assert_eq!(same.fscore(0.002).f, 1.0);

        // Shifted along the normal by d, less than the spacing: every NN distance is exactly d.
        let d = 0.004f32;
        let shifted: Vec<Vec3> = grid.iter().map(|p| *p + Vec3::Z * d).collect();
        let nn = NnDistances::compute(&grid, &shifted).expect("non-empty sets");
        let ch = nn.chamfer();
        let d = f64::from(d);
        assert!(close(ch.l1, d) && close(ch.l2, d * d), "{ch:?}");
        let f: Vec<f64> = [0.002, 0.005, 0.01].map(|tau| nn.fscore(tau).f).to_vec();
        assert_eq!(f, [0.0, 1.0, 1.0]);
    }

    #[test]
    fn sums_do_not_depend_on_thread_count() {
        let (r, c) = (random_points(3 * SUM_CHUNK, 3), random_points(2 * SUM_CHUNK + 5, 4));
        let two = NnDistances::compute(&r, &c).expect("non-empty sets");
        let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
        let one = one_thread.install(|| NnDistances::compute(&r, &c)).expect("non-empty sets");
        assert_eq!(one, two);
        assert_eq!(one_thread.install(|| one.chamfer()), two.chamfer());
    }

    #[test]
    fn empty_sets_fail() {
        let p = random_points(3, 5);
        assert!(NnDistances::compute(&p, &[]).is_err());
        assert!(chamfer(&[], &p).is_err());
    }
}
