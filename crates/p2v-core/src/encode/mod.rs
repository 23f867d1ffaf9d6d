//! The encoder: a clean mesh in its input frame → tokens, as a plain sequence of named stages.
//!
//! ```text
//! pivot-R: (watertight) → normalize → pseudonormals → active voxels → pivots → tokens
//! pyramid (shares): (watertight) → normalize → pseudonormals → coarse pivots → coarse plane
//!          refinement → block scores → allocation map → pivots per level in its blocks → tokens
//! pyramid (budget): (watertight) → normalize → pseudonormals → pivots of every level below the
//!          finest, refined → their error per block → budgeted allocation (rd) → those pivots
//!          kept in their blocks, the finest level's computed in its blocks → tokens
//! ```
//!
//! One module per step: [`sign`] (pseudonormals), [`crate::geom::active`] (active voxels and
//! their triangles), [`pivot`] (closest points and the feasibility rules), [`pyramid`] (block scores,
//! allocation, pivots per level), [`refine`] (coarse planes fitted for the decoder), [`rd`]
//! (the budgeted allocation), [`policy`]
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
pub mod rd;
pub mod refine;
pub mod sign;

use std::str::FromStr;

use crate::error::{Error, Result};
use crate::format::{
    AllocationRecord, BudgetRecord, FORMAT_VERSION, SourceInfo, TokenMeta, TokenSet,
};
use crate::geom::active::{VoxelFilter, active_counts};
use crate::geom::grid::{Grid, MAX_RESOLUTION};
use crate::geom::mesh::TriMesh;
use crate::geom::normalize::{DEFAULT_MARGIN, Normalization};
use crate::limits::{MemoryLimit, encode_bytes};
use crate::repair::{WatertightOptions, make_watertight};
use crate::stages::Stages;
use pivot::{MeshQueries, PivotOptions, PivotStats, Pivots, compute_pivots_with};
use pyramid::{
    BLOCK_VOXELS, BlockMap, PyramidOptions, Score, active_blocks, allocate, block_token_counts,
    error_scores, keep_in_blocks, paper_scores, pivots_in_blocks, point_blocks, residual_scores,
    score_samples,
};
use rd::{Budget, LevelCosts, allocate_budget};
use refine::{
    REFINE_POINTS, even_points, even_points_from, in_row_order, level_points, lifted_field,
    refine_planes,
};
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
    /// A pyramid whose blocks take the levels that minimize the estimated decoded error for a
    /// token budget ([`rd`]).
    Budgeted {
        /// Token grid resolutions, ascending, as for [`Preset::Pyramid`].
        levels: Vec<u32>,
        /// The token budget.
        budget: rd::Budget,
    },
}

/// The named pyramid presets of SPEC §4 with fixed shares: name, levels, ratios.
/// `pyramid-512-paper` is the paper's; `pyramid-512` itself is budgeted
/// ([`BUDGETED_PRESETS`]).
pub const PYRAMID_PRESETS: [(&str, &[u32], &[f64]); 2] = [
    ("pyramid-512-paper", &[128, 256, 512], &[0.85, 0.10, 0.05]),
    ("pyramid-1024", &[128, 256, 512, 1024], &[0.50, 0.35, 0.12, 0.03]),
];

/// The default budget of `pyramid-512`, a share of the tokens of `pivot-512`: the trade the
/// rate–distortion curves of the shared watertight meshes favour (README, "Rate and
/// distortion").
pub const PYRAMID_512_BUDGET: rd::Budget = rd::Budget::Share(0.2);

/// Finest voxels per block edge of a budgeted pyramid (SPEC §4 has 32 for the paper's shares):
/// the rate–distortion optimization gives each block the level it is worth, so smaller blocks
/// follow the surface's needs more closely. Measured at a budget of 0.2 of pivot-512's tokens,
/// decoded at 512, p2s ×10⁻³ for blocks of 32, 16 and 8: spot 0.0148, 0.0144, 0.0139; fandisk
/// 0.0107, 0.0099, 0.0090 (at 0.1: 0.0217, 0.0152, 0.0131). The map costs `(r_max/8)³` bytes
/// (256 KiB at 512, beside about 1.8 MB of tokens on spot).
pub const BUDGET_BLOCK_VOXELS: u32 = 8;

/// The named budgeted pyramid presets: name, levels, budget.
pub const BUDGETED_PRESETS: [(&str, &[u32], rd::Budget); 1] =
    [("pyramid-512", &[128, 256, 512], PYRAMID_512_BUDGET)];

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
            Preset::Budgeted { levels, budget } => BUDGETED_PRESETS
                .iter()
                .find(|(_, l, b)| l == levels && b == budget)
                .map_or_else(|| "pyramid-custom".to_string(), |(name, _, _)| name.to_string()),
        }
    }

    /// The token levels, ascending.
    pub fn levels(&self) -> Vec<u32> {
        match self {
            Preset::Pivot { res } => vec![*res],
            Preset::Pyramid { levels, .. } | Preset::Budgeted { levels, .. } => levels.clone(),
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
            Preset::Budgeted { levels, budget } => {
                budget.validate()?;
                validate_levels(levels, BUDGET_BLOCK_VOXELS)
            }
            Preset::Pyramid { levels, ratios } => {
                validate_levels(levels, BLOCK_VOXELS)?;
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

/// Rejects pyramid levels that do not fit SPEC §4 with blocks of `block_voxels` finest voxels
/// per edge: 2 to 8 ascending resolutions, the finest a multiple of the block size, each
/// dividing the finest and a multiple of the blocks per axis.
fn validate_levels(levels: &[u32], block_voxels: u32) -> Result<()> {
    if levels.len() < 2 || levels.len() > 8 || !levels.windows(2).all(|w| w[0] < w[1]) {
        return Err(Error::options(format!(
            "pyramid levels {levels:?} must be 2 to 8 ascending resolutions"
        )));
    }
    for &r in levels {
        Grid::new(r)?;
    }
    let r_max = levels[levels.len() - 1];
    if !r_max.is_multiple_of(block_voxels) {
        return Err(Error::options(format!(
            "the finest pyramid level {r_max} must be a multiple of the block size {block_voxels}"
        )));
    }
    let blocks = r_max / block_voxels;
    if let Some(r) = levels.iter().find(|&&r| !r.is_multiple_of(blocks) || !r_max.is_multiple_of(r))
    {
        return Err(Error::options(format!(
            "pyramid level {r} must divide {r_max} and be a multiple of the {blocks} blocks per axis"
        )));
    }
    Ok(())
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
        if let Some((_, levels, budget)) = BUDGETED_PRESETS.iter().find(|(name, _, _)| *name == s) {
            return Ok(Preset::Budgeted { levels: levels.to_vec(), budget: *budget });
        }
        let bad = || {
            Error::options(format!(
                "unknown preset {s:?}: use pivot-R with R in 2..={MAX_RESOLUTION} (e.g. pivot-256, pivot-512), pyramid-512, pyramid-512-paper or pyramid-1024"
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
            let plane = opts.pivot.plane;
            let mut queries = MeshQueries::new(&unit, &normals);
            let (active, lists) =
                stages.run("active voxels", || queries.active_voxels(grid, plane, |_| true));
            queries.release_triangles();
            let pivots = stages.run("pivots", || {
                compute_pivots_with(&queries, &active, lists.as_ref(), &normals, &opts.pivot)
            });
            (vec![pivots], None)
        }
        Preset::Pyramid { ratios, .. } => {
            let (pivots, map) = encode_pyramid(&unit, &normals, &levels, ratios, opts, stages)?;
            (pivots, Some((map, None)))
        }
        Preset::Budgeted { budget, .. } => {
            let (pivots, map, record) =
                encode_budgeted(&unit, &normals, &levels, *budget, opts, stages)?;
            (pivots, Some((map, Some(record))))
        }
    };
    let mut pivot_stats = PivotStats::default();
    for p in &pivots {
        pivot_stats += p.stats;
    }
    let active_voxels = pivots.iter().map(Pivots::len).collect();
    let pyramid = block_map.is_some();
    let (block_map, budget) = block_map.map_or((None, None), |(m, b)| (Some(m), b));
    let tokens = stages.run("tokens", || TokenSet {
        meta: TokenMeta {
            format: "p2v".into(),
            version: FORMAT_VERSION,
            preset: opts.preset.name(),
            levels: levels.clone(),
            ratios: match (&opts.preset, &block_map) {
                (Preset::Pyramid { ratios, .. }, _) => ratios.clone(),
                // A budgeted allocation's shares are its outcome, recorded like the given ones.
                (Preset::Budgeted { .. }, Some(map)) => {
                    let counts = map.blocks_per_level(levels.len());
                    let total = counts.iter().sum::<usize>().max(1) as f64;
                    counts.iter().map(|&c| c as f64 / total).collect()
                }
                _ => Vec::new(),
            },
            r_max: levels.last().copied().unwrap_or_default(),
            margin: opts.margin,
            normalization,
            pivot: opts.pivot.into(),
            watertight: opts.watertight.map(Into::into),
            block_voxels: block_map.as_ref().map(|m| levels[levels.len() - 1] / m.blocks()),
            allocation: pyramid
                .then(|| AllocationRecord { budget, ..AllocationRecord::from(opts.pyramid) }),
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
    let coarse_opts = PivotOptions { plane: opts.pyramid.coarse_planes, ..opts.pivot };
    let queries = MeshQueries::new(unit, normals);
    let (active, lists) = stages
        .run("active voxels", || queries.active_voxels(coarse_grid, coarse_opts.plane, |_| true));
    let mut coarse = stages.run("pivots", || {
        compute_pivots_with(&queries, &active, lists.as_ref(), normals, &coarse_opts)
    });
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
                let owner = point_blocks(points, coarse_grid, blocks, &active_blocks);
                residual_scores(&owner, residual, active_blocks.len())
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

/// Where the check points of [`encode_budgeted`] start in each triangle's sequence
/// ([`even_points_from`]): past the points of any refinement, so that none is a fitted point.
const CHECK_POINTS_SKIP: usize = 1 << 20;

/// Check points of [`encode_budgeted`] per active block (at least [`REFINE_POINTS`] in all):
/// a block's error is a sum over the points in it, whose noise depends on their number in
/// the block, not in the mesh, and the allocation reads the differences between levels,
/// measured at the same points. Measured at a budget of 0.2, p2s as a share of pivot-256's
/// decoded at 512, against 175,000 points in all (13 a block on igea): quadknot 1.033 → 0.988,
/// torus 1.111 → 1.095, sphere.ply 1.003 → 0.963, ico4 0.995 → 0.954, ADIS16480 0.840 →
/// 0.769, spot 0.981 → 0.972, igea 0.872 → 0.856, fandisk 0.770 → 0.776 (350,000 in all:
/// quadknot 1.004, torus 1.096); igea's encode 1.11 → 1.29 s. 52 is 700,000 points over
/// igea's 13,387 active blocks: four times the points of before, where quadknot first fell
/// below pivot-256; not fitted further.
const CHECK_POINTS_PER_BLOCK: usize = 52;

/// The budgeted pyramid stages of [`encode_with`] ([`rd`]): every level below the finest on the
/// whole grid, its planes refined for the decoder's lifting ([`refine_planes`]) and its decoded
/// error measured per block at evenly spread points; the finest level's tokens counted per
/// block ([`active_counts`]) and its error estimated from the two levels below; the allocation
/// that fits the budget; each level's tokens kept in its own blocks, and the finest level's
/// pivots computed in its blocks only.
///
/// The finest level's pivots are not computed everywhere because that alone is the encode of
/// `pivot-r_max`; the levels below it cost a quarter of that and less, and the count of the
/// finest level's active voxels less again. The count makes a share of the budget one of
/// `pivot-r_max`'s tokens up to the inner walls it drops, which the level below's share
/// estimates: with `4 N₂₅₆` for them, the default budget of 0.2 spent between 0.1965 and
/// 0.2052 of them on the shared meshes and corpus, with the count 0.1990–0.2000.
fn encode_budgeted(
    unit: &TriMesh,
    normals: &Pseudonormals,
    levels: &[u32],
    budget: Budget,
    opts: &EncodeOptions,
    stages: &mut Stages<'_>,
) -> Result<(Vec<Pivots>, BlockMap, BudgetRecord)> {
    let top = levels.len() - 1;
    let r_max = levels[top];
    let blocks = r_max / BUDGET_BLOCK_VOXELS;
    let coarse_grid = Grid::new(levels[0])?;
    let coarse_opts = PivotOptions { plane: opts.pyramid.coarse_planes, ..opts.pivot };
    let queries = MeshQueries::new(unit, normals);
    // Made once the coarsest level's active blocks are known; in the rows of the finest grid,
    // where points one after another read the same tokens.
    let mut check_points = Vec::new();
    let mut check_blocks = Vec::new();
    let mut below = Vec::with_capacity(top);
    let mut blocks_active = Vec::new();
    // Per level below the finest, per active block.
    let mut errors: Vec<Vec<f64>> = Vec::with_capacity(top);
    let mut tokens: Vec<Vec<u64>> = Vec::with_capacity(top);
    // Per active block, the active voxels of the level below the finest.
    let mut voxels = Vec::new();
    for &r in &levels[..top] {
        let grid = Grid::new(r)?;
        let (active, lists) = stages
            .run("active voxels", || queries.active_voxels(grid, coarse_opts.plane, |_| true));
        let mut pivots = stages.run("pivots", || {
            compute_pivots_with(&queries, &active, lists.as_ref(), normals, &coarse_opts)
        });
        if blocks_active.is_empty() {
            blocks_active = active_blocks(&pivots.keys, r, blocks);
            let n = (CHECK_POINTS_PER_BLOCK * blocks_active.len()).max(REFINE_POINTS);
            let finest = Grid::new(r_max)?;
            check_points = stages.run("refine points", || {
                in_row_order(&even_points_from(unit, n, CHECK_POINTS_SKIP), finest)
            });
            check_blocks = stages.run("block scores", || {
                point_blocks(&check_points, coarse_grid, blocks, &blocks_active)
            });
        }
        let points =
            stages.run("refine points", || in_row_order(&even_points(unit, level_points(r)), grid));
        stages.run("refine", || refine_planes(&mut pivots, &points, r_max, &coarse_opts));
        // The error is measured at points the planes were not fitted to: the fit's own
        // residual is smaller the more unknowns a block has per point, which would favour the
        // finer level. Measured at a budget of 0.2: spot p2s 0.0143 → 0.0142, fandisk 0.0090 →
        // 0.0088.
        let check = &check_points;
        let field =
            stages.run("block scores", || lifted_field(&pivots, check, r_max, &coarse_opts));
        let sums = stages
            .run("block scores", || residual_scores(&check_blocks, &field, blocks_active.len()));
        // Each check point stands for the same area.
        let per_point = unit.area() / check_points.len().max(1) as f64;
        errors.push(sums.into_iter().map(|e| e * per_point).collect());
        tokens.push(block_token_counts(&pivots.keys, r, blocks, &blocks_active));
        if r == levels[top - 1] {
            voxels = block_token_counts(&active.keys, r, blocks, &blocks_active);
        }
        below.push(pivots);
    }
    let grid = Grid::new(r_max)?;
    let counts = stages.run("finest count", || active_counts(unit, grid, BUDGET_BLOCK_VOXELS));
    // The finest level's tokens per block: its active voxels, less the share of them that the
    // level below dropped in the block (inner walls of overlapping parts). Blocks without a
    // token of the coarsest level count none: every level drops their surface as inner wall.
    let kept = &tokens[top - 1];
    let finest: Vec<u64> = (0..blocks_active.len())
        .map(|b| {
            let count = u64::from(counts[blocks_active[b] as usize]);
            if kept[b] < voxels[b] {
                (count as f64 * kept[b] as f64 / voxels[b] as f64).round() as u64
            } else {
                count
            }
        })
        .collect();
    let costs = stages.run("allocation", || finest_estimate(levels, &errors, &tokens, &finest));
    let (mut map, mut record) =
        stages.run("allocation", || allocate_budget(blocks, &blocks_active, &costs, budget))?;
    let below_top = below[top - 1].clone();
    let mut pivots: Vec<Pivots> =
        below.into_iter().enumerate().map(|(l, p)| keep_level(p, &mut map, l as u8)).collect();
    let mut finest = stages.run("pivots", || {
        pivots_in_blocks(&queries, normals, grid, &mut map, top as u8, &opts.pivot)
    });
    // The finest level's blocks also adopt the pivots beside them in empty blocks, and the
    // sign repair may drop some; where that came out over the budget, the finest blocks of
    // least estimated gain per token go down one level, whose tokens are known, until the
    // budget holds.
    let spent = |p: &[Pivots], f: &Pivots| p.iter().map(Pivots::len).sum::<usize>() + f.len();
    let excess = (spent(&pivots, &finest) as u64).saturating_sub(record.tokens);
    if excess > 0 {
        let actual = block_token_counts(&finest.keys, r_max, blocks, &blocks_active);
        let mut order: Vec<usize> = (0..blocks_active.len())
            .filter(|&b| map.as_slice()[blocks_active[b] as usize] == top as u8)
            .collect();
        let gain = |b: usize| {
            let (e, t) = (&costs.errors[b], &costs.tokens[b]);
            (e[top - 1] - e[top]) / (t[top].saturating_sub(t[top - 1]).max(1)) as f64
        };
        order.sort_by(|&a, &b| gain(a).total_cmp(&gain(b)).then(a.cmp(&b)));
        let mut saved = 0u64;
        for b in order {
            if saved >= excess {
                break;
            }
            saved += actual[b].saturating_sub(costs.tokens[b][top - 1]);
            map.set_flat(blocks_active[b] as usize, (top - 1) as u8);
            record.demoted_blocks += 1;
        }
        finest.retain(|v| map.level_of_voxel(v, r_max) == Some(top as u8));
        pivots[top - 1] = keep_level(below_top, &mut map, (top - 1) as u8);
    }
    pivots.push(finest);
    Ok((pivots, map, record))
}

/// The pivots of level `level` of the whole grid cut down to that level's blocks of `map`; at
/// levels above the coarsest, as for the finest level ([`pivots_in_blocks`]), the empty blocks
/// that pivots beside the level's blocks reach are adopted.
fn keep_level(mut p: Pivots, map: &mut BlockMap, level: u8) -> Pivots {
    let res = p.grid.res();
    if level > 0 {
        let near = map.near_level_test(res, level);
        p.retain(|v| near.keeps(v));
        keep_in_blocks(&mut p, map, level);
    } else {
        p.retain(|v| map.level_of_voxel(v, res) == Some(0));
    }
    p
}

/// The costs of every level per active block: the measured ones of the levels below the
/// finest, and for the finest its tokens `finest` as counted ([`encode_budgeted`]) and an
/// estimated error, since it is not computed before the allocation:
/// the error falls by the block's own rate between the two levels below, taken between `1/4`
/// (second order: a smooth patch's distance from a plane grows with `h²`) and 1 (no gain), or
/// by `r / r_max` (first order, as at a sharp edge) where there is only one level below.
fn finest_estimate(
    levels: &[u32],
    errors: &[Vec<f64>],
    tokens: &[Vec<u64>],
    finest: &[u64],
) -> LevelCosts {
    let top = levels.len() - 1;
    let step = f64::from(levels[top]) / f64::from(levels[top - 1]);
    let (errors, tokens) = (0..finest.len())
        .map(|b| {
            let mut e: Vec<f64> = errors.iter().map(|level| level[b]).collect();
            let mut t: Vec<u64> = tokens.iter().map(|level| level[b]).collect();
            let last = e[top - 1];
            let rate = if top >= 2 && e[top - 2] > 0.0 {
                (last / e[top - 2]).clamp(0.25, 1.0)
            } else {
                1.0 / step
            };
            e.push(last * rate);
            t.push(finest[b]);
            (e, t)
        })
        .unzip();
    LevelCosts { errors, tokens }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::closest::test_meshes::{icosphere, rng};
    use rand::Rng;

    /// On arbitrary closed meshes (icospheres with a random radius per vertex) a budgeted
    /// pyramid spends at most its share of the tokens of `pivot-r_max` itself, and decodes
    /// closed. With an overlapping copy, whose inner walls every level drops, the finest
    /// level's drops are estimated from the level below's, and the share is not exact
    /// (measured at levels 16/32/64: 0.1386–0.1523 of the tokens for a budget of 0.15,
    /// 0.1986–0.2030 for 0.2); those decode closed too.
    #[test]
    fn a_budget_share_holds_against_pivot_r_max_on_random_closed_meshes() {
        let mut checked = 0;
        for seed in 0..6 {
            let mut r = rng(seed);
            let sphere = icosphere(3, 0.4);
            // Every third one a thin rod: there `4 N₃₂` is 1.005 of pivot-64's tokens, on the
            // spheres 0.94–0.97 (an estimate of 4× the level below would hold by luck there).
            let stretch =
                if seed % 3 == 2 { glam::Vec3::new(0.12, 0.12, 1.2) } else { glam::Vec3::ONE };
            let positions: Vec<glam::Vec3> = sphere
                .positions
                .iter()
                .map(|&p| p * r.random_range(0.7..1.0f32) * stretch)
                .collect();
            let mut mesh = TriMesh::new(positions, sphere.triangles.clone()).expect("mesh");
            if seed % 2 == 1 {
                let k = mesh.positions.len() as u32;
                let shifted: Vec<glam::Vec3> =
                    mesh.positions.iter().map(|&p| p + glam::Vec3::new(0.3, 0.1, 0.0)).collect();
                mesh.positions.extend(shifted);
                mesh.triangles.extend(sphere.triangles.iter().map(|t| t.map(|i| i + k)));
            }
            let encode = |preset| {
                let opts = EncodeOptions { preset, ..EncodeOptions::default() };
                encode_with(&mesh, &opts, None, &mut Stages::default()).expect("encode").tokens
            };
            let pivot = encode(Preset::Pivot { res: 64 }).len();
            for share in [0.15, 0.2, 0.3] {
                let budget = Budget::Share(share);
                let tokens = encode(Preset::Budgeted { levels: vec![16, 32, 64], budget });
                let one_part = seed % 2 == 0;
                assert!(
                    !one_part || tokens.len() as f64 <= share * pivot as f64,
                    "seed {seed}, share {share}: {} tokens, pivot-64 {pivot}",
                    tokens.len()
                );
                let decoded = crate::decode::decode_with(
                    &tokens,
                    &crate::DecodeOptions::default(),
                    &mut Stages::default(),
                )
                .expect("decode");
                assert!(decoded.mesh.topology().is_watertight(), "seed {seed}, share {share}");
                checked += 1;
            }
        }
        assert_eq!(checked, 18);
    }
}
