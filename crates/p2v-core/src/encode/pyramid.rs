//! Pyramid allocation (SPEC §4, paper §3.2): which macro-block gets which token level, and the
//! pivots of each level in its own blocks only.
//!
//! The normalized cube is cut into `B³` macro-blocks, `B = r_max / R_max` with
//! [`BLOCK_VOXELS`] `= R_max = 32`; a block of level `r` holds `(r/B)³` voxels of the grid of
//! resolution `r`. A block is *active* when an active voxel of the coarsest level lies in it
//! (every finer active voxel lies in an active coarse one: its closed cube is inside the coarse
//! voxel's). Active blocks are ranked by a score and cut by quantiles into levels: the lowest
//! scores get the coarsest level ([`allocate`]). Two scores:
//!
//! - [`Score::Paper`], the paper's curvature score ([`paper_scores`]):
//!   `S_B = (c̄ + λ_var σ_c + λ_grad ‖∇c̄‖ + λ_n η̄) √N` over the `N` surface samples of the block,
//!   with `c̄`, `σ_c` the mean and standard deviation of `|H|` ([`crate::geom::curvature`]), `‖∇c̄‖`
//!   the central-difference gradient of `c̄` over the face-neighbouring active blocks (one-sided
//!   where a neighbour is missing, 0 where both are), and `η̄` the mean of `1 − n·n̄` between the
//!   samples' face normals and their normalized mean.
//! - [`Score::Error`]: the error the coarsest level's tokens leave in the block, which the
//!   encoder can measure: blocks where coarse planes miss the surface (sharp edges, thin parts,
//!   detail) go to fine levels, flat and gently curved blocks stay coarse. Where the coarse
//!   tokens are kept and lifted, it is the decoded field's residual after
//!   [`crate::encode::refine::refine_planes`], summed over the block's evenly spread points
//!   ([`residual_scores`]): the error of the field the decoder will make, with the averaging of
//!   neighbouring planes. Otherwise (no block keeps the coarsest level) it is each sample's
//!   distance from the plane of its own coarse token, summed over the block's samples
//!   ([`error_scores`]; area-weighted, since samples are area-uniform).
//!
//! Blocks that no sample falls in score 0 and so get the coarsest level.
//!
//! A budgeted pyramid (`crate::encode::rd`) uses this module's block bookkeeping
//! ([`active_blocks`], [`residual_scores`], [`block_token_counts`], [`keep_in_blocks`],
//! [`pivots_in_blocks`]) with blocks of `crate::encode::BUDGET_BLOCK_VOXELS` instead of
//! [`BLOCK_VOXELS`], and no ranking.
//!
//! Cost: sampling and scoring `O(S log T)` for `S` samples; [`pivots_in_blocks`] computes
//! pivots only in the blocks of its level and a one-voxel halo around them (so that every
//! kept pivot sees the same neighbours as in a full-grid encode), never the whole grid.

use glam::{DVec3, UVec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::encode::pivot::{MeshQueries, PivotOptions, Pivots, PlaneRule, compute_pivots_with};
use crate::encode::sign::Pseudonormals;
use crate::error::{Error, Result};
use crate::format::AllocationRecord;
pub use crate::format::{BlockMap, Score};
use crate::geom::curvature::{sample_curvature, vertex_mean_curvature};
use crate::geom::grid::{Grid, unpack};
use crate::geom::mesh::TriMesh;
use crate::geom::sample::{SurfaceSamples, sample_surface_with_triangles};

/// `R_max`: voxels per block edge at the finest level (SPEC §4).
pub const BLOCK_VOXELS: u32 = 32;

/// How a pyramid is built: how blocks are scored, and which plane coarse tokens stand for.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PyramidOptions {
    /// Which score ranks the blocks.
    pub score: Score,
    /// `λ_var` of the paper's score: weight of the curvature's standard deviation.
    pub lambda_var: f64,
    /// `λ_grad`: weight of the curvature gradient across blocks.
    pub lambda_grad: f64,
    /// `λ_n`: weight of the normal deviation.
    pub lambda_n: f64,
    /// Surface samples the paper's score is measured on (and the error score when no block
    /// keeps the coarsest level; otherwise it reads [`crate::encode::refine::even_points`]).
    pub samples: usize,
    /// Seed of the samples.
    pub seed: u64,
    /// The plane rule of the tokens of every level below `r_max`, which the decoder lifts onto
    /// the finer grid (the finest level keeps [`PivotOptions::plane`]).
    pub coarse_planes: PlaneRule,
}

impl Default for PyramidOptions {
    fn default() -> Self {
        PyramidOptions {
            score: Score::default(),
            lambda_var: 0.5,
            lambda_grad: 0.3,
            lambda_n: 3.0,
            samples: 100_000,
            seed: 0,
            coarse_planes: PlaneRule::PatchFit,
        }
    }
}

impl From<PyramidOptions> for AllocationRecord {
    fn from(o: PyramidOptions) -> AllocationRecord {
        let PyramidOptions {
            score,
            lambda_var,
            lambda_grad,
            lambda_n,
            samples,
            seed,
            coarse_planes,
        } = o;
        AllocationRecord {
            score,
            lambda_var,
            lambda_grad,
            lambda_n,
            samples,
            seed,
            coarse_planes,
            budget: None,
        }
    }
}

impl PyramidOptions {
    /// Rejects negative or non-finite weights and sample counts out of `1..=10⁸`.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [
            ("lambda-var", self.lambda_var),
            ("lambda-grad", self.lambda_grad),
            ("lambda-n", self.lambda_n),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::options(format!("--{name} must be finite and >= 0, not {v}")));
            }
        }
        if !(1..=100_000_000).contains(&self.samples) {
            return Err(Error::options(format!(
                "score samples must be in 1..=100000000, not {}",
                self.samples
            )));
        }
        Ok(())
    }
}

/// The flat indices ([`BlockMap::index`] order) of the blocks of a `blocks³` block grid that
/// contain one of the voxels `keys` (grid of resolution `res`), ascending.
pub fn active_blocks(keys: &[u64], res: u32, blocks: u32) -> Vec<u32> {
    let per = res / blocks;
    let n = blocks;
    let mut out: Vec<u32> = keys
        .iter()
        .map(|&k| {
            let b = unpack(k) / per;
            (b.x * n + b.y) * n + b.z
        })
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// Per point: the position of its block in `active` (ascending flat block indices of a
/// `blocks³` grid; `grid` the coarsest level's), if any.
pub fn point_blocks(
    points: &[glam::Vec3],
    grid: Grid,
    blocks: u32,
    active: &[u32],
) -> Vec<Option<usize>> {
    let lookup = ActiveLookup::new(grid.res(), blocks, active);
    points.par_iter().map(|&p| lookup.position(grid.cell_of(p))).collect()
}

/// Where the voxels of a grid lie among the active blocks of its `blocks³` block grid, in
/// `O(1)` a voxel: the passes over every voxel or point searched the sorted active blocks
/// and divided each coordinate by the block size, which the compiler does not know.
/// Memory: one `u32` per block and per voxel of an edge.
struct ActiveLookup {
    blocks: u32,
    /// Per voxel coordinate, its block coordinate.
    block_of: Vec<u32>,
    /// Per flat block index, its position in the active blocks, `u32::MAX` if inactive.
    slot: Vec<u32>,
}

impl ActiveLookup {
    /// The lookup of a grid of resolution `res` with `blocks` blocks per axis, `active` its
    /// active blocks' flat indices, ascending.
    fn new(res: u32, blocks: u32, active: &[u32]) -> ActiveLookup {
        let per = res / blocks;
        let mut slot = vec![u32::MAX; (blocks as usize).pow(3)];
        for (i, &b) in active.iter().enumerate() {
            slot[b as usize] = i as u32;
        }
        ActiveLookup { blocks, block_of: (0..res).map(|c| c / per).collect(), slot }
    }

    /// The position among the active blocks of the block of voxel `v`, if it is active.
    #[inline]
    fn position(&self, v: UVec3) -> Option<usize> {
        let [x, y, z] = v.to_array().map(|c| self.block_of[c as usize]);
        let i = self.slot[((x * self.blocks + y) * self.blocks + z) as usize];
        (i != u32::MAX).then_some(i as usize)
    }
}

/// Area-uniform samples of `mesh` for scoring ([`PyramidOptions::samples`], seed).
pub fn score_samples(mesh: &TriMesh, opts: &PyramidOptions) -> Result<SurfaceSamples> {
    sample_surface_with_triangles(mesh, opts.samples, opts.seed)
}

/// The paper's score (module docs) of each active block (`active`, ascending flat indices of a
/// `blocks³` grid over the normalized cube), from samples of `mesh` (normalized frame). `grid`
/// is the coarsest level's grid, which assigns samples to blocks like voxels are.
pub fn paper_scores(
    mesh: &TriMesh,
    samples: &SurfaceSamples,
    grid: Grid,
    blocks: u32,
    active: &[u32],
    opts: &PyramidOptions,
) -> Vec<f64> {
    let curvature = vertex_mean_curvature(mesh);
    let owner = point_blocks(&samples.points, grid, blocks, active);
    let n = active.len();
    let (mut count, mut sum, mut sum_sq) = (vec![0.0f64; n], vec![0.0f64; n], vec![0.0f64; n]);
    let mut normal_sum = vec![DVec3::ZERO; n];
    let normal_of = |s: usize| {
        let [a, b, c] = mesh.corners(samples.triangles[s] as usize).map(|p| p.as_dvec3());
        (b - a).cross(c - a).normalize_or_zero()
    };
    for (s, b) in owner.iter().enumerate() {
        let Some(b) = *b else { continue };
        let k =
            f64::from(sample_curvature(mesh, &curvature, samples.triangles[s], samples.points[s]));
        count[b] += 1.0;
        sum[b] += k;
        sum_sq[b] += k * k;
        normal_sum[b] += normal_of(s);
    }
    let mean_normal: Vec<DVec3> = normal_sum.iter().map(|n| n.normalize_or_zero()).collect();
    let mut deviation = vec![0.0f64; n];
    for (s, b) in owner.iter().enumerate() {
        if let Some(b) = *b {
            deviation[b] += 1.0 - normal_of(s).dot(mean_normal[b]);
        }
    }
    let mean: Vec<Option<f64>> =
        (0..n).map(|b| (count[b] > 0.0).then(|| sum[b] / count[b])).collect();
    let at = |x: i64, y: i64, z: i64| -> Option<f64> {
        let m = i64::from(blocks);
        if [x, y, z].iter().any(|&c| c < 0 || c >= m) {
            return None;
        }
        let flat = ((x * m + y) * m + z) as u32;
        active.binary_search(&flat).ok().and_then(|i| mean[i])
    };
    (0..n)
        .map(|b| {
            let Some(c_mean) = mean[b] else { return 0.0 };
            let flat = active[b];
            let m = blocks;
            let (x, y, z) =
                (i64::from(flat / (m * m)), i64::from((flat / m) % m), i64::from(flat % m));
            let mut grad_sq = 0.0;
            for (dx, dy, dz) in [(1, 0, 0), (0, 1, 0), (0, 0, 1)] {
                let d = match (at(x + dx, y + dy, z + dz), at(x - dx, y - dy, z - dz)) {
                    (Some(p), Some(q)) => 0.5 * (p - q),
                    (Some(p), None) => p - c_mean,
                    (None, Some(q)) => c_mean - q,
                    (None, None) => 0.0,
                };
                grad_sq += d * d;
            }
            let var = (sum_sq[b] / count[b] - c_mean * c_mean).max(0.0);
            let eta = deviation[b] / count[b];
            (c_mean
                + opts.lambda_var * var.sqrt()
                + opts.lambda_grad * grad_sq.sqrt()
                + opts.lambda_n * eta)
                * count[b].sqrt()
        })
        .collect()
}

/// The error score (module docs) of each active block: the sum over the block's samples of
/// the distance from the sample to the plane of the coarse token of its voxel. `coarse` are the
/// pivots of the coarsest level over the whole grid.
pub fn error_scores(
    samples: &SurfaceSamples,
    coarse: &Pivots,
    blocks: u32,
    active: &[u32],
) -> Vec<f64> {
    let grid = coarse.grid;
    let owner = point_blocks(&samples.points, grid, blocks, active);
    let errors: Vec<Option<(usize, f64)>> = samples
        .points
        .par_iter()
        .zip(&owner)
        .map(|(&x, &b)| {
            let b = b?;
            let cell = grid.cell_of(x);
            let t = coarse.keys.binary_search(&crate::geom::grid::pack(cell)).ok()?;
            let c = grid.cell_center(cell);
            let p = coarse.points[t].as_dvec3();
            let n = (c - p).normalize_or_zero();
            Some((b, (x.as_dvec3() - p).dot(n).abs()))
        })
        .collect();
    let mut scores = vec![0.0f64; active.len()];
    for (b, e) in errors.into_iter().flatten() {
        scores[b] += e;
    }
    scores
}

/// The decoded-error score of each of `n` active blocks: the sum of `|residual|` over the
/// points that lie in the block (`owner`, per point, from [`point_blocks`]), each point
/// standing for the same area.
pub fn residual_scores(owner: &[Option<usize>], residual: &[f64], n: usize) -> Vec<f64> {
    let mut scores = vec![0.0f64; n];
    for (b, r) in owner.iter().zip(residual) {
        if let Some(b) = *b {
            scores[b] += r.abs();
        }
    }
    scores
}

/// How many of `n` ranked blocks each level gets: the cumulative shares of `ratios` (which sum
/// to 1), rounded, so that the counts add up to `n`.
pub fn quantile_counts(n: usize, ratios: &[f64]) -> Vec<usize> {
    let total: f64 = ratios.iter().sum();
    let mut cum = 0.0;
    let mut prev = 0usize;
    ratios
        .iter()
        .enumerate()
        .map(|(i, &r)| {
            cum += r;
            let end =
                if i + 1 == ratios.len() { n } else { ((cum / total) * n as f64).round() as usize };
            let end = end.clamp(prev, n);
            let count = end - prev;
            prev = end;
            count
        })
        .collect()
}

/// The allocation map: the active blocks `active` (ascending flat indices of a `blocks³` grid)
/// sorted by `scores` (ties by block index, so the map is deterministic), cut by
/// [`quantile_counts`] into the levels of `ratios`, lowest scores to level 0.
pub fn allocate(blocks: u32, active: &[u32], scores: &[f64], ratios: &[f64]) -> Result<BlockMap> {
    let mut order: Vec<usize> = (0..active.len()).collect();
    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]).then(active[a].cmp(&active[b])));
    let mut levels = vec![BlockMap::INACTIVE; (blocks as usize).pow(3)];
    let mut rank = order.into_iter();
    for (level, count) in quantile_counts(active.len(), ratios).into_iter().enumerate() {
        for b in rank.by_ref().take(count) {
            levels[active[b] as usize] = level as u8;
        }
    }
    BlockMap::new(blocks, levels)
}

/// The pivots of the active voxels of `grid` (the mesh of `queries`, normalized frame) that lie
/// in the blocks `map` gives level `level`,
/// and in the empty blocks next to them, which then take the level.
///
/// Only the voxels in those blocks and a one-voxel halo around them are found and solved: the
/// halo holds every neighbour a kept voxel's exact closest point and sign repair read, so the
/// kept pivots are those of a full-grid encode (and equal them when every block has the level).
/// Empty blocks are adopted because block activity comes from the coarsest grid, and a face
/// lying exactly on a block wall can round to touch the fine voxels on both sides of the wall
/// but the coarse voxels on one side only: without the voxels of the other side, the fine
/// surface there would have a crack along the wall.
pub fn pivots_in_blocks(
    queries: &MeshQueries<'_>,
    normals: &Pseudonormals,
    grid: Grid,
    map: &mut BlockMap,
    level: u8,
    opts: &PivotOptions,
) -> Pivots {
    let (active, lists) =
        queries.active_voxels(grid, opts.plane, map.near_level_test(grid.res(), level));
    let mut pivots = compute_pivots_with(queries, &active, lists.as_ref(), normals, opts);
    keep_in_blocks(&mut pivots, map, level);
    pivots
}

/// Keeps the pivots of `pivots` that lie in the blocks `map` gives level `level`, after giving
/// that level to the empty blocks that hold one of them ([`pivots_in_blocks`] says why).
/// `pivots` must lie in or within one voxel of the level's blocks, as [`pivots_in_blocks`]
/// computes them; pivots of the whole grid are first cut down to those.
pub fn keep_in_blocks(pivots: &mut Pivots, map: &mut BlockMap, level: u8) {
    let res = pivots.grid.res();
    let adopted: Vec<UVec3> = pivots
        .keys
        .iter()
        .map(|&k| map.block_of(unpack(k), res))
        .filter(|&b| map.level(b).is_none())
        .collect();
    for b in adopted {
        map.set(b, level);
    }
    pivots.retain(|v| map.level_of_voxel(v, res) == Some(level));
}

/// Per active block (`active`, ascending flat indices of a `blocks³` grid): how many of the
/// voxels `keys` (grid of resolution `res`) lie in it. Voxels of other blocks are not counted.
pub fn block_token_counts(keys: &[u64], res: u32, blocks: u32, active: &[u32]) -> Vec<u64> {
    let lookup = ActiveLookup::new(res, blocks, active);
    let mut counts = vec![0u64; active.len()];
    for &k in keys {
        if let Some(i) = lookup.position(unpack(k)) {
            counts[i] += 1;
        }
    }
    counts
}

/// Colours of the levels in [`level_map_mesh`], finest first: red, blue, green, cyan (the
/// paper's figure 8 for 512, 256, 128, …), then magenta and yellow.
pub const LEVEL_COLORS: [[u8; 4]; 6] = [
    [220, 40, 40, 255],
    [40, 80, 220, 255],
    [40, 180, 60, 255],
    [40, 200, 210, 255],
    [200, 60, 200, 255],
    [220, 200, 40, 255],
];
/// Colour of faces outside every active block (or of levels past [`LEVEL_COLORS`]).
pub const NO_LEVEL_COLOR: [u8; 4] = [150, 150, 150, 255];

/// The allocation map drawn on a mesh: `mesh` (any frame) with every face coloured by the
/// level of the block its centroid falls in, reading positions through `unit` (the same mesh
/// in the normalized frame of `map`) and `levels` levels. Faces get vertices of their own, so
/// that colours do not bleed across block walls; returns the mesh and one colour per vertex.
pub fn level_map_mesh(
    mesh: &TriMesh,
    unit: &TriMesh,
    map: &BlockMap,
    levels: usize,
) -> Result<(TriMesh, Vec<[u8; 4]>)> {
    let mut positions = Vec::with_capacity(3 * mesh.triangles.len());
    let mut colors = Vec::with_capacity(3 * mesh.triangles.len());
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = unit.corners(t);
        let centroid = (a + b + c) / 3.0;
        let color = map
            .level(map.block_at(centroid))
            .and_then(|l| levels.checked_sub(1 + usize::from(l)))
            .and_then(|rank| LEVEL_COLORS.get(rank).copied())
            .unwrap_or(NO_LEVEL_COLOR);
        positions.extend(mesh.corners(t));
        colors.extend([color; 3]);
    }
    let triangles =
        (0..mesh.triangles.len() as u32).map(|t| [3 * t, 3 * t + 1, 3 * t + 2]).collect();
    Ok((TriMesh::new(positions, triangles)?, colors))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::active::VoxelFilter;
    use crate::geom::grid::pack;

    /// Tokens and points are counted in the block that holds them, found by the definition:
    /// the block whose `per³` voxels hold the voxel, searched among the active ones; at a
    /// power of two voxels per block and not (12), inactive blocks counting nothing.
    #[test]
    fn counts_and_owners_are_by_the_block_that_holds_each_voxel() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for (res, blocks) in [(48u32, 4u32), (64, 4), (16, 16)] {
            let per = res / blocks;
            let grid = Grid::new(res).expect("grid");
            let voxels: Vec<UVec3> = (0..3000)
                .map(|_| UVec3::from_array([0; 3].map(|_| rng.random_range(0..res))))
                .collect();
            let mut keys: Vec<u64> = voxels.iter().map(|&v| pack(v)).collect();
            keys.sort_unstable();
            let flat = |v: UVec3| {
                let b = v / per;
                (b.x * blocks + b.y) * blocks + b.z
            };
            // Every other block of those holding a voxel.
            let active: Vec<u32> =
                active_blocks(&keys, res, blocks).into_iter().step_by(2).collect();
            let expected: Vec<u64> = active
                .iter()
                .map(|&b| keys.iter().filter(|&&k| flat(unpack(k)) == b).count() as u64)
                .collect();
            assert!(expected.iter().sum::<u64>() < keys.len() as u64);
            assert_eq!(block_token_counts(&keys, res, blocks, &active), expected);
            let points: Vec<glam::Vec3> =
                voxels.iter().map(|&v| grid.cell_center(v).as_vec3()).collect();
            let owners = point_blocks(&points, grid, blocks, &active);
            for (v, owner) in voxels.iter().zip(owners) {
                assert_eq!(owner, active.binary_search(&flat(*v)).ok(), "{res}/{blocks} {v}");
            }
        }
    }

    #[test]
    fn quantile_counts_add_up_and_follow_the_ratios() {
        assert_eq!(quantile_counts(100, &[0.85, 0.10, 0.05]), vec![85, 10, 5]);
        assert_eq!(quantile_counts(7, &[0.5, 0.5]), vec![4, 3]);
        assert_eq!(quantile_counts(3, &[0.0, 0.0, 1.0]), vec![0, 0, 3]);
        assert_eq!(quantile_counts(0, &[0.85, 0.10, 0.05]), vec![0, 0, 0]);
        for n in 0..50 {
            assert_eq!(quantile_counts(n, &[0.5, 0.35, 0.12, 0.03]).iter().sum::<usize>(), n);
        }
    }

    #[test]
    fn allocation_gives_the_lowest_scores_the_coarsest_level() {
        let active = [0u32, 3, 5, 7];
        let map = allocate(2, &active, &[4.0, 1.0, 3.0, 2.0], &[0.5, 0.25, 0.25]).expect("map");
        assert_eq!(map.as_slice(), &[2, 255, 255, 0, 255, 1, 255, 0]);
        assert_eq!(map.blocks_per_level(3), vec![2, 1, 1]);
    }

    #[test]
    fn halo_reaches_one_voxel_into_neighbouring_blocks() {
        let mut levels = vec![0u8; 8];
        levels[1] = 1; // block (0, 0, 1)
        let map = BlockMap::new(2, levels).expect("map");
        // Grid 8: 4 voxels per block; block (0,0,1) holds z in 4..8.
        assert!(map.near_level(UVec3::new(0, 0, 4), 8, 1));
        assert!(map.near_level(UVec3::new(3, 3, 3), 8, 1));
        assert!(!map.near_level(UVec3::new(0, 0, 2), 8, 1));
        assert!(!map.near_level(UVec3::new(5, 0, 5), 8, 1));
        assert!(map.near_level(UVec3::new(4, 3, 5), 8, 1));
    }

    /// The active voxels, their lists and hits among the voxels near a level's blocks are the
    /// same whether the filter refuses the far triangles whole or voxel by voxel.
    #[test]
    fn skipping_far_triangles_changes_no_voxel_list_or_hit() {
        use crate::geom::active::{ActiveHits, ActiveVoxels};
        use crate::geom::closest::PreparedTriangles;
        use crate::geom::closest::test_meshes::shared_obj;
        let mesh = shared_obj("spot.obj");
        let tris = PreparedTriangles::new(&mesh);
        let res = 64;
        let grid = Grid::new(res).expect("grid");
        // 8³ blocks, a few of them of level 1.
        let levels: Vec<u8> = (0..512).map(|b| u8::from(b % 37 == 5)).collect();
        let map = BlockMap::new(8, levels).expect("map");
        let (whole, alone) = (map.near_level_test(res, 1), map.near_level_test(res, 1));
        let by_voxel = |v: UVec3| alone.keeps(v);
        let refused = (0..mesh.triangles.len())
            .filter(|&t| {
                let c = mesh.corners(t).map(|p| grid.cell_of(p));
                !whole.may_keep(c[0].min(c[1]).min(c[2]), c[0].max(c[1]).max(c[2]))
            })
            .count();
        assert!(refused > 0 && refused < mesh.triangles.len(), "{refused} refused");
        let lists = ActiveVoxels::find_where(&mesh, grid, by_voxel);
        assert!(!lists.is_empty());
        let skipped = ActiveVoxels::find_where(&mesh, grid, map.near_level_test(res, 1));
        assert_eq!(
            (&skipped.keys, &skipped.offsets, &skipped.tris),
            (&lists.keys, &lists.offsets, &lists.tris)
        );
        let a = ActiveHits::find_where(&mesh, &tris, grid, whole);
        let b = ActiveHits::find_where(&mesh, &tris, grid, by_voxel);
        assert_eq!(a.keys, b.keys);
        for (x, y) in a.hits.iter().zip(&b.hits) {
            assert_eq!((x.point, x.triangle, x.feature), (y.point, y.triangle, y.feature));
        }
    }

    #[test]
    fn the_block_wise_near_level_test_agrees_with_near_level() {
        // 4³ blocks: blocks far from, beside and of level 1, on grids of 1 and 4 voxels per
        // block; one block of level 1 inside, one on the map's corner.
        let mut levels = vec![0u8; 64];
        levels[(4 + 2) * 4 + 1] = 1; // block (1, 2, 1)
        levels[(3 * 4) * 4 + 3] = 1; // block (3, 0, 3)
        levels[3] = BlockMap::INACTIVE;
        let map = BlockMap::new(4, levels).expect("map");
        for res in [4, 16] {
            let test = map.near_level_test(res, 1);
            for x in 0..res {
                for y in 0..res {
                    for z in 0..res {
                        let v = UVec3::new(x, y, z);
                        assert_eq!(test.keeps(v), map.near_level(v, res, 1), "{v} at {res}");
                    }
                }
            }
            // Boxes of 1 to 3 voxels a side: refused only where no voxel is kept, and some
            // refused.
            let mut refused = 0;
            for size in 0..3 {
                for x in 0..res {
                    for y in 0..res {
                        for z in 0..res {
                            let lo = UVec3::new(x, y, z);
                            let hi = (lo + size).min(UVec3::splat(res - 1));
                            let kept = (lo.x..=hi.x).any(|i| {
                                (lo.y..=hi.y)
                                    .any(|j| (lo.z..=hi.z).any(|k| test.keeps(UVec3::new(i, j, k))))
                            });
                            let may = test.may_keep(lo, hi);
                            assert!(may || !kept, "{lo}..={hi} at {res}");
                            refused += usize::from(!may);
                        }
                    }
                }
            }
            assert!(refused > 0, "at {res}");
        }
    }
}
