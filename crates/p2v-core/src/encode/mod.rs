//! The encoder: a clean mesh in its input frame → tokens, as a plain sequence of named stages.
//!
//! ```text
//! pivot-R: (watertight) → normalize → pseudonormals → active voxels → pivots → tokens
//! pyramid: (watertight) → normalize → pseudonormals → coarse pivots → coarse plane refinement
//!          → block scores → allocation map → pivots per level in its blocks → tokens
//! ```
//!
//! One module per step: [`sign`] (pseudonormals), [`crate::geom::active`] (active voxels and
//! their triangles), [`pivot`] (closest points and the feasibility rules), [`pyramid`] (block scores,
//! allocation, pivots per level), [`refine`] (coarse planes fitted for the decoder), [`policy`]
//! (the sign mode a mesh needs). This layer may use `geom`, `io`, `format`, `decode` (the
//! refinement fits planes for the decoder's lifting) and `repair` (the conversion before
//! encoding), never `eval`.
//!
//! Cost: about linear in the triangles and the active voxels; [`crate::limits`] estimates the
//! memory before the work starts.

pub mod overlap;
pub mod pivot;
pub mod policy;
pub mod pyramid;
pub mod refine;
pub mod sign;

use std::str::FromStr;

use crate::error::{Error, Result};
use crate::format::{FORMAT_VERSION, SourceInfo, TokenMeta, TokenSet};
use crate::geom::active::ActiveVoxels;
use crate::geom::grid::{Grid, MAX_RESOLUTION};
use crate::geom::mesh::TriMesh;
use crate::geom::normalize::{DEFAULT_MARGIN, Normalization};
use crate::limits::{MemoryLimit, encode_bytes};
use crate::repair::{WatertightOptions, make_watertight};
use crate::stages::Stages;
use pivot::{MeshQueries, PivotOptions, PivotStats, Pivots, compute_pivots, compute_pivots_with};
use pyramid::{
    BLOCK_VOXELS, BlockMap, PyramidOptions, Score, active_blocks, allocate, error_scores,
    paper_scores, pivots_in_blocks, residual_scores, score_samples,
};
use refine::{REFINE_POINTS, even_points, refine_planes};
use sign::Pseudonormals;

/// A named token layout.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum Preset {
    /// `pivot-R`: every active voxel of one grid of resolution `R`.
    Pivot {
        /// The grid resolution.
        res: u32,
    },
    /// A pyramid (SPEC §4): macro-blocks of `R_max = 32` voxels at the finest level, each
    /// given one of `levels` by its score, in the shares `ratios` (coarsest first).
    Pyramid {
        /// Token grid resolutions, ascending; each a multiple of `B = r_max / 32`.
        levels: Vec<u32>,
        /// Share of the active blocks per level, summing to 1.
        ratios: Vec<f64>,
    },
}

/// The named pyramid presets of SPEC §4: name, levels, ratios.
pub const PYRAMID_PRESETS: [(&str, &[u32], &[f64]); 2] = [
    ("pyramid-512", &[128, 256, 512], &[0.85, 0.10, 0.05]),
    ("pyramid-1024", &[128, 256, 512, 1024], &[0.50, 0.35, 0.12, 0.03]),
];

impl Preset {
    /// The preset's name: `pivot-512`, `pyramid-512`, or `pyramid-custom` for levels and
    /// ratios of the user's own.
    pub fn name(&self) -> String {
        match self {
            Preset::Pivot { res } => format!("pivot-{res}"),
            Preset::Pyramid { levels, ratios } => PYRAMID_PRESETS
                .iter()
                .find(|(_, l, r)| l == levels && r == ratios)
                .map_or_else(|| "pyramid-custom".to_string(), |(name, _, _)| name.to_string()),
        }
    }

    /// The token levels, ascending.
    pub fn levels(&self) -> Vec<u32> {
        match self {
            Preset::Pivot { res } => vec![*res],
            Preset::Pyramid { levels, .. } => levels.clone(),
        }
    }

    /// The finest level.
    pub fn r_max(&self) -> u32 {
        self.levels().last().copied().unwrap_or_default()
    }

    /// Rejects resolutions out of range, and pyramids whose levels or ratios do not fit
    /// (SPEC §4).
    pub fn validate(&self) -> Result<()> {
        match self {
            Preset::Pivot { res } => Grid::new(*res).map(|_| ()),
            Preset::Pyramid { levels, ratios } => {
                if levels.len() < 2 || levels.len() > 8 || !levels.windows(2).all(|w| w[0] < w[1]) {
                    return Err(Error::options(format!(
                        "pyramid levels {levels:?} must be 2 to 8 ascending resolutions"
                    )));
                }
                for &r in levels {
                    Grid::new(r)?;
                }
                let r_max = self.r_max();
                if !r_max.is_multiple_of(BLOCK_VOXELS) {
                    return Err(Error::options(format!(
                        "the finest pyramid level {r_max} must be a multiple of the block size {BLOCK_VOXELS}"
                    )));
                }
                let blocks = r_max / BLOCK_VOXELS;
                if let Some(r) =
                    levels.iter().find(|&&r| !r.is_multiple_of(blocks) || !r_max.is_multiple_of(r))
                {
                    return Err(Error::options(format!(
                        "pyramid level {r} must divide {r_max} and be a multiple of the {blocks} blocks per axis"
                    )));
                }
                if ratios.len() != levels.len() {
                    return Err(Error::options(format!(
                        "{} ratios for {} levels: give one ratio per level",
                        ratios.len(),
                        levels.len()
                    )));
                }
                let sum: f64 = ratios.iter().sum();
                if ratios.iter().any(|r| !(r.is_finite() && *r >= 0.0)) || (sum - 1.0).abs() > 1e-3
                {
                    return Err(Error::options(format!(
                        "pyramid ratios {ratios:?} must be >= 0 and sum to 1 (they sum to {sum})"
                    )));
                }
                Ok(())
            }
        }
    }
}

impl Default for Preset {
    fn default() -> Self {
        Preset::Pivot { res: 512 }
    }
}

impl FromStr for Preset {
    type Err = Error;

    fn from_str(s: &str) -> Result<Preset> {
        if let Some((_, levels, ratios)) = PYRAMID_PRESETS.iter().find(|(name, _, _)| *name == s) {
            return Ok(Preset::Pyramid { levels: levels.to_vec(), ratios: ratios.to_vec() });
        }
        let bad = || {
            Error::options(format!(
                "unknown preset {s:?}: use pivot-R with R in 2..={MAX_RESOLUTION} (e.g. pivot-256, pivot-512), pyramid-512 or pyramid-1024"
            ))
        };
        let res = s.strip_prefix("pivot-").ok_or_else(bad)?.parse::<u32>().map_err(|_| bad())?;
        let preset = Preset::Pivot { res };
        preset.validate()?;
        Ok(preset)
    }
}

/// Options of [`encode_with`] and [`crate::encode()`].
#[derive(Debug, Clone, PartialEq)]
pub struct EncodeOptions {
    /// Token layout.
    pub preset: Preset,
    /// How a pyramid's blocks are scored (unused by `pivot-R`).
    pub pyramid: PyramidOptions,
    /// Margin of the normalization, normalized units.
    pub margin: f64,
    /// Feasibility rules and sign mode of the pivots.
    pub pivot: PivotOptions,
    /// Convert the mesh into a watertight one first ([`make_watertight`]); recorded in the
    /// token file's metadata.
    pub watertight: Option<WatertightOptions>,
    /// Refuse the work up front when its memory estimate is over this ([`crate::limits`]).
    pub memory_limit: MemoryLimit,
}

impl Default for EncodeOptions {
    fn default() -> Self {
        EncodeOptions {
            preset: Preset::default(),
            pyramid: PyramidOptions::default(),
            margin: DEFAULT_MARGIN,
            pivot: PivotOptions::default(),
            watertight: None,
            memory_limit: MemoryLimit::default(),
        }
    }
}

/// Tokens and what it took to make them.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// The tokens.
    pub tokens: TokenSet,
    /// Active voxels per level (pyramids: in the blocks of the level).
    pub active_voxels: Vec<usize>,
    /// What the feasibility rules did, summed over levels.
    pub pivot_stats: PivotStats,
}

/// Encodes a clean mesh (input frame; see [`TriMesh::clean`]) into tokens, after converting
/// it into a watertight one when [`EncodeOptions::watertight`] says so.
///
/// Fails with [`crate::ErrorKind::ResourceLimit`] before the work when its memory estimate
/// ([`crate::limits`]) is over [`EncodeOptions::memory_limit`].
pub fn encode_with(
    mesh: &TriMesh,
    opts: &EncodeOptions,
    source: Option<SourceInfo>,
    stages: &mut Stages<'_>,
) -> Result<Encoded> {
    mesh.validate()?;
    opts.preset.validate()?;
    opts.pyramid.validate()?;
    opts.pivot.validate()?;
    if let Some(w) = &opts.watertight {
        w.validate()?;
    }
    let converted;
    let mesh = match &opts.watertight {
        Some(w) => {
            converted =
                stages.run("watertight", || make_watertight(mesh, w, opts.memory_limit))?.mesh;
            &converted
        }
        None => mesh,
    };
    let levels = opts.preset.levels();
    let normalization = Normalization::fit(mesh, opts.margin)?;
    let unit_area = mesh.area() * normalization.scale * normalization.scale;
    opts.memory_limit.check(
        encode_bytes(unit_area, mesh.triangles.len(), &levels),
        &format!("encoding {} triangles at {}", mesh.triangles.len(), opts.preset.name()),
    )?;
    let unit = stages.run("normalize", || normalization.apply(mesh));
    let normals = stages.run("pseudonormals", || Pseudonormals::new(&unit));
    let (pivots, block_map) = match &opts.preset {
        Preset::Pivot { res } => {
            let grid = Grid::new(*res)?;
            let active = stages.run("active voxels", || ActiveVoxels::find(&unit, grid));
            (
                vec![
                    stages.run("pivots", || compute_pivots(&unit, &active, &normals, &opts.pivot)),
                ],
                None,
            )
        }
        Preset::Pyramid { ratios, .. } => {
            let (pivots, map) = encode_pyramid(&unit, &normals, &levels, ratios, opts, stages)?;
            (pivots, Some(map))
        }
    };
    let mut pivot_stats = PivotStats::default();
    for p in &pivots {
        pivot_stats += p.stats;
    }
    let active_voxels = pivots.iter().map(Pivots::len).collect();
    let pyramid = block_map.is_some();
    let tokens = stages.run("tokens", || TokenSet {
        meta: TokenMeta {
            format: "p2v".into(),
            version: FORMAT_VERSION,
            preset: opts.preset.name(),
            levels: levels.clone(),
            ratios: match &opts.preset {
                Preset::Pyramid { ratios, .. } => ratios.clone(),
                Preset::Pivot { .. } => Vec::new(),
            },
            r_max: levels.last().copied().unwrap_or_default(),
            margin: opts.margin,
            normalization,
            pivot: opts.pivot.into(),
            watertight: opts.watertight.map(Into::into),
            block_voxels: pyramid.then_some(BLOCK_VOXELS),
            allocation: pyramid.then_some(opts.pyramid.into()),
            source,
            tool_version: env!("CARGO_PKG_VERSION").into(),
        },
        pivots: pivots.iter().flat_map(|p| p.points.iter().copied()).collect(),
        signs: pivots.iter().flat_map(|p| p.signs.iter().copied()).collect(),
        levels: pivots
            .iter()
            .enumerate()
            .flat_map(|(l, p)| std::iter::repeat_n(l as u8, p.points.len()))
            .collect(),
        block_map,
    });
    tokens.validate()?;
    Ok(Encoded { tokens, active_voxels, pivot_stats })
}

/// The pyramid stages of [`encode_with`]: pivots of the coarsest level everywhere (they score the
/// blocks and are the tokens of the coarse blocks), their planes refined for the decoder's
/// lifting ([`refine_planes`]), block scores, the allocation map, then the pivots of each finer
/// level in its own blocks only ([`pivots_in_blocks`]).
fn encode_pyramid(
    unit: &TriMesh,
    normals: &Pseudonormals,
    levels: &[u32],
    ratios: &[f64],
    opts: &EncodeOptions,
    stages: &mut Stages<'_>,
) -> Result<(Vec<Pivots>, BlockMap)> {
    let r_max = levels.last().copied().unwrap_or_default();
    let blocks = r_max / BLOCK_VOXELS;
    let coarse_grid = Grid::new(levels[0])?;
    let active = stages.run("active voxels", || ActiveVoxels::find(unit, coarse_grid));
    let coarse_opts = PivotOptions { plane: opts.pyramid.coarse_planes, ..opts.pivot };
    let queries = MeshQueries::new(unit);
    let mut coarse =
        stages.run("pivots", || compute_pivots_with(&queries, &active, normals, &coarse_opts));
    let active_blocks = active_blocks(&coarse.keys, coarse_grid.res(), blocks);
    // The coarsest tokens are lifted onto a finer grid wherever they are kept; the points and
    // the field's residual at them also give the error score.
    let refined = (levels.len() > 1 && ratios[0] > 0.0).then(|| {
        let points = stages.run("refine points", || even_points(unit, REFINE_POINTS));
        let residual =
            stages.run("refine", || refine_planes(&mut coarse, &points, r_max, &coarse_opts));
        (points, residual)
    });
    // One level with every block needs no ranking (and gives the pivot-r_max tokens).
    let ranked = ratios.iter().filter(|&&r| r > 0.0).count() > 1;
    let scores = if ranked {
        match (opts.pyramid.score, &refined) {
            (Score::Error, Some((points, residual))) => stages.run("block scores", || {
                residual_scores(points, residual, coarse_grid, blocks, &active_blocks)
            }),
            (score, _) => {
                let samples = stages.run("score samples", || score_samples(unit, &opts.pyramid))?;
                stages.run("block scores", || match score {
                    Score::Paper => paper_scores(
                        unit,
                        &samples,
                        coarse_grid,
                        blocks,
                        &active_blocks,
                        &opts.pyramid,
                    ),
                    Score::Error => error_scores(&samples, &coarse, blocks, &active_blocks),
                })
            }
        }
    } else {
        vec![0.0; active_blocks.len()]
    };
    let mut map = stages.run("allocation", || allocate(blocks, &active_blocks, &scores, ratios))?;
    coarse.retain(|v| map.level_of_voxel(v, coarse_grid.res()) == Some(0));
    let mut pivots = vec![coarse];
    for (l, &r) in levels.iter().enumerate().skip(1) {
        let grid = Grid::new(r)?;
        let level = l as u8;
        let level_opts = if l + 1 < levels.len() { coarse_opts } else { opts.pivot };
        pivots.push(stages.run("pivots", || {
            pivots_in_blocks(&queries, normals, grid, &mut map, level, &level_opts)
        }));
    }
    Ok((pivots, map))
}
