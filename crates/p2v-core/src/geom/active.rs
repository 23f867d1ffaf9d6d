//! Active voxels: the voxels whose closed cube a triangle of the mesh intersects (SPEC §2), and
//! the exact closest surface point of every active voxel's centre, found from the triangles
//! that intersect the voxel and its 26 neighbours alone.
//!
//! Input: a mesh in the normalized frame and a [`Grid`]. The overlap test is the exact
//! separating-axis test of Akenine-Möller ("Fast 3D triangle-box overlap testing", 2001) in
//! `f64` grid units, closed (touching counts), so a face lying on a grid plane activates the
//! voxels on both sides.
//!
//! Triangle-driven: each triangle visits only the voxels of its own bounding box, with no tree
//! descent. Two ways compute the same voxels and hits:
//! - [`ActiveVoxels`] sorts every `(voxel, triangle)` pair of the grid once and keeps the
//!   per-voxel triangle lists (the coarse levels' fitted planes read them); `O(T + P log P)`
//!   for `P` pairs. It is the reference of the other.
//! - [`ActiveHits`] cuts the grid into slabs of [`SLAB_VOXELS`] along `x` and sorts the pairs
//!   of one slab at a time, so they stay in cache, then finds each voxel's neighbours in the
//!   short rows of its own slab and the two beside it; it keeps only the keys and the hits.
//!   Same cost in order, without the sort of every pair of the grid at once.
//!
//! Both sort pairs by `(voxel, triangle)` and visit candidates in the same order, which makes
//! the results equal to each other and independent of the thread count.

use glam::{DVec3, UVec3, Vec3};
use rayon::prelude::*;
use smallvec::SmallVec;

use crate::geom::closest::{Feature, Hit, PreparedTriangles};
use crate::geom::grid::{CellIndex, Grid, below_index, floor_index, group_by_bucket, pack, unpack};
use crate::geom::mesh::TriMesh;

/// Which voxels an active-voxel pass considers ([`ActiveVoxels::find_where`]): any
/// `Fn(UVec3) -> bool`, or a filter that can also refuse whole boxes of voxels.
pub trait VoxelFilter: Sync {
    /// Whether voxel `v` is considered.
    fn keeps(&self, v: UVec3) -> bool;

    /// Whether some voxel of the box `lo..=hi` may be considered: `false` only where
    /// [`VoxelFilter::keeps`] refuses them all, so that a triangle whose candidate voxels lie
    /// in such a box is skipped before its overlap tests. Same voxels either way.
    fn may_keep(&self, _lo: UVec3, _hi: UVec3) -> bool {
        true
    }
}

impl<F: Fn(UVec3) -> bool + Sync> VoxelFilter for F {
    fn keeps(&self, v: UVec3) -> bool {
        self(v)
    }
}

/// The active voxels of a mesh with, per voxel, the triangles that intersect it (CSR layout).
#[derive(Debug, Clone)]
pub struct ActiveVoxels {
    /// The grid the voxels belong to.
    pub grid: Grid,
    /// Packed keys ([`crate::geom::grid::pack`]) of the active voxels, sorted ascending.
    pub keys: Vec<u64>,
    /// `tris[offsets[v]..offsets[v + 1]]` are the triangles intersecting voxel `v`, ascending.
    pub offsets: Vec<u32>,
    /// Triangle indices, grouped by voxel.
    pub tris: Vec<u32>,
    index: CellIndex,
}

impl ActiveVoxels {
    /// Finds the active voxels of `mesh` (normalized frame) on `grid`.
    pub fn find(mesh: &TriMesh, grid: Grid) -> ActiveVoxels {
        Self::find_where(mesh, grid, |_| true)
    }

    /// Finds the active voxels of `mesh` (normalized frame) on `grid` among the voxels that
    /// `keep` accepts; the others are skipped before their overlap test.
    pub fn find_where(mesh: &TriMesh, grid: Grid, keep: impl VoxelFilter) -> ActiveVoxels {
        let slabs = slab_lists(mesh, grid, &keep);
        let total = slabs.iter().map(|s| s.cells.len()).sum();
        let mut keys = Vec::with_capacity(total);
        let mut offsets = Vec::with_capacity(total + 1);
        offsets.push(0u32);
        let mut tris = Vec::with_capacity(slabs.iter().map(|s| s.tris.len()).sum());
        for slab in &slabs {
            keys.extend(slab.cells.iter().map(|&c| pack(c)));
            let base = tris.len() as u32;
            offsets.extend(slab.offsets[1..].iter().map(|&o| base + o));
            tris.extend_from_slice(&slab.tris);
        }
        let index = CellIndex::new(grid.res(), &keys);
        ActiveVoxels { grid, keys, offsets, tris, index }
    }

    /// Number of active voxels.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether no voxel is active.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The triangles intersecting active voxel `v`.
    pub fn triangles_of(&self, v: usize) -> &[u32] {
        &self.tris[self.offsets[v] as usize..self.offsets[v + 1] as usize]
    }

    /// The position of the voxel `idx` in `keys`, if it is active.
    pub fn find_cell(&self, idx: UVec3) -> Option<usize> {
        self.index.find(&self.keys, idx)
    }

    /// The exact closest point of the mesh (its triangles `tris`) to the centre of active voxel `v`
    /// (`closest_near`).
    pub fn closest_hit(&self, tris: &PreparedTriangles, v: usize) -> Hit {
        let idx = unpack(self.keys[v]);
        closest_near(self.grid, tris, idx, self.triangles_of(v), |n| {
            self.find_cell(n).map(|w| self.triangles_of(w))
        })
    }
}

/// The active voxels of a mesh with the closest hit of each centre, found slab by slab (see the
/// module docs); equal to [`ActiveVoxels`] and its [`ActiveVoxels::closest_hit`].
#[derive(Debug, Clone)]
pub struct ActiveHits {
    /// The grid the voxels belong to.
    pub grid: Grid,
    /// Packed keys of the active voxels, sorted ascending.
    pub keys: Vec<u64>,
    /// The closest point of the mesh to each voxel's centre.
    pub hits: Vec<Hit>,
    index: CellIndex,
}

/// Voxels per slab along `x`: a triangle across two slabs is bucketed in both (its overlap
/// tests are not repeated), and thicker slabs hold more pairs at once.
pub const SLAB_VOXELS: u32 = 8;

impl ActiveHits {
    /// The active voxels of `mesh` (normalized frame, triangles prepared as `tris`) on `grid`
    /// among those `keep` accepts, and their closest hits. Like [`ActiveVoxels::find_where`], a
    /// voxel's closest point is then sought among the triangles of its accepted neighbours only.
    pub fn find_where(
        mesh: &TriMesh,
        tris: &PreparedTriangles,
        grid: Grid,
        keep: impl VoxelFilter,
    ) -> ActiveHits {
        let lists = slab_lists(mesh, grid, &keep);
        // A neighbour of a slab's voxel lies in that slab or the one before or after it.
        let list_of = |n: UVec3| {
            let slab = &lists[(n.x / SLAB_VOXELS) as usize];
            slab.position(n).map(|w| slab.list(w))
        };
        // Each slab writes its own part of one buffer: no per-slab vectors to join.
        let unset =
            Hit { point: Vec3::ZERO, triangle: u32::MAX, feature: Feature::Face, dist_sq: 0.0 };
        let mut hits = vec![unset; lists.iter().map(|s| s.cells.len()).sum()];
        let mut parts = Vec::with_capacity(lists.len());
        let mut rest = hits.as_mut_slice();
        for slab in &lists {
            let (part, after) = rest.split_at_mut(slab.cells.len());
            parts.push(part);
            rest = after;
        }
        parts.into_par_iter().zip(&lists).for_each(|(part, slab)| {
            for (v, hit) in part.iter_mut().enumerate() {
                *hit = closest_near(grid, tris, slab.cells[v], slab.list(v), list_of);
            }
        });
        let keys: Vec<u64> = lists.iter().flat_map(|s| s.cells.iter().map(|&c| pack(c))).collect();
        let index = CellIndex::new(grid.res(), &keys);
        ActiveHits { grid, keys, hits, index }
    }

    /// The hits of every voxel of `active`, by [`ActiveVoxels::closest_hit`]: the reference of
    /// [`ActiveHits::find_where`].
    pub fn from_active(active: &ActiveVoxels, tris: &PreparedTriangles) -> ActiveHits {
        let hits = (0..active.len()).into_par_iter().map(|v| active.closest_hit(tris, v)).collect();
        let index = CellIndex::new(active.grid.res(), &active.keys);
        ActiveHits { grid: active.grid, keys: active.keys.clone(), hits, index }
    }

    /// Number of active voxels.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether no voxel is active.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The position of the voxel `idx` in `keys`, if it is active.
    pub fn find_cell(&self, idx: UVec3) -> Option<usize> {
        self.index.find(&self.keys, idx)
    }
}

/// The active voxels of `grid` that `keep` accepts, slab by slab: each triangle is bucketed in
/// the slabs its overlap test visits (a counting sort, so triangles stay ascending in every
/// bucket), and the slabs are solved in parallel.
fn slab_lists(mesh: &TriMesh, grid: Grid, keep: &impl VoxelFilter) -> Vec<SlabLists> {
    let (starts, bucketed, spans) = triangles_by_slab(mesh, grid.res(), SLAB_VOXELS, keep);
    let lists = (0..starts.len() - 1)
        .into_par_iter()
        .map(|s| {
            let bucket = &bucketed[starts[s] as usize..starts[s + 1] as usize];
            SlabLists::build(mesh, grid, s as u32 * SLAB_VOXELS, bucket, keep)
        })
        .collect();
    // Freed only now: freed before the slabs are built, its 8 bytes a triangle raise glibc's
    // mmap threshold, the slabs' buffers then come from the heap, which gives memory back
    // later (igea pivot-512: 5.5 MB more at the peak).
    drop(spans);
    lists
}

/// The triangles of `mesh` (normalized frame) whose overlap tests on the grid of resolution
/// `res` visit each slab of `thickness` voxels along `x`, ascending in every slab: the slabs'
/// starts (one more than the slabs), the bucketed triangle indices, and each triangle's slabs.
/// A triangle whose candidate voxels `keep` refuses as a box is in no slab.
fn triangles_by_slab(
    mesh: &TriMesh,
    res: u32,
    thickness: u32,
    keep: &impl VoxelFilter,
) -> SlabBuckets {
    let slabs = res.div_ceil(thickness) as usize;
    let spans: Vec<std::ops::Range<u32>> = (0..mesh.triangles.len())
        .into_par_iter()
        .map(|t| {
            let (first, last) = candidate_box(grid_corners(mesh, t, res), res);
            if keep.may_keep(first, last) {
                first.x / thickness..last.x / thickness + 1
            } else {
                0..0
            }
        })
        .collect();
    let (starts, bucketed) = group_by_bucket(
        slabs,
        spans
            .iter()
            .enumerate()
            .flat_map(|(t, span)| span.clone().map(move |s| (s as usize, t as u32))),
    );
    (starts, bucketed, spans)
}

/// What [`triangles_by_slab`] returns.
type SlabBuckets = (Vec<u32>, Vec<u32>, Vec<std::ops::Range<u32>>);

/// The number of active voxels of `grid` (those [`ActiveVoxels::find`] finds, by the same
/// overlap test) in each block of `block³` voxels, flat index `(bx n + by) n + bz` for
/// `n = res / block` blocks per side; `block` must divide the resolution.
///
/// Why: a budgeted pyramid needs the finest level's tokens per block before it decides which
/// blocks to compute at that level. Neither closest points nor triangle lists are made: one
/// bit per voxel of a slab `block` voxels thick, so memory is `block · res² / 8` bytes a
/// thread. Cost: the overlap tests of the active-voxel stage alone (igea at 512: 0.16 s on one
/// thread, 0.08 s on two).
///
/// # Panics
/// When `block` is 0 or does not divide the grid's resolution.
pub fn active_counts(mesh: &TriMesh, grid: Grid, block: u32) -> Vec<u32> {
    let res = grid.res();
    assert!(block > 0 && res.is_multiple_of(block), "blocks of {block} voxels do not tile {res}");
    let n = (res / block) as usize;
    let (starts, bucketed, spans) = triangles_by_slab(mesh, res, block, &|_| true);
    // Per coordinate, its block: read per active voxel instead of divisions by a block size
    // the compiler does not know (igea pyramid-512, one thread: finest count 0.124 -> 0.119 s).
    let block_of: Vec<usize> = (0..res).map(|c| (c / block) as usize).collect();
    let per_slab: Vec<Vec<u32>> = (0..n)
        .into_par_iter()
        .map(|s| {
            let x0 = s as u32 * block;
            let bucket = &bucketed[starts[s] as usize..starts[s + 1] as usize];
            let (plane, row) = (res as usize * res as usize, res as usize);
            let mut bits = vec![0u64; (block as usize * plane).div_ceil(64)];
            for &t in bucket {
                let tri = grid_corners(mesh, t as usize, res);
                overlapping_voxels(
                    tri,
                    res,
                    x0..x0 + block,
                    |_| true,
                    |idx| {
                        let at =
                            (idx.x - x0) as usize * plane + idx.y as usize * row + idx.z as usize;
                        bits[at / 64] |= 1 << (at % 64);
                    },
                );
            }
            let mut counts = vec![0u32; n * n];
            // The bits come in rising order, so the row `(x, y)` of each is found by walking
            // the rows along with them, `res` bits each.
            let (mut row_start, mut y) = (0usize, 0usize);
            for (w, &word) in bits.iter().enumerate() {
                let mut rest = word;
                while rest != 0 {
                    let at = w * 64 + rest.trailing_zeros() as usize;
                    rest &= rest - 1;
                    while at >= row_start + row {
                        row_start += row;
                        y = if y + 1 == row { 0 } else { y + 1 };
                    }
                    counts[block_of[y] * n + block_of[at - row_start]] += 1;
                }
            }
            counts
        })
        .collect();
    // Freed after the slabs, as in `slab_lists`.
    drop(spans);
    per_slab.concat()
}

/// The active voxels of one slab `[x0, x0 + SLAB_VOXELS)` with their triangle lists, and a
/// row index over them.
struct SlabLists {
    x0: u32,
    res: u32,
    /// The voxels, in key order.
    cells: Vec<UVec3>,
    /// `tris[offsets[v]..offsets[v + 1]]` intersect `cells[v]`, ascending.
    offsets: Vec<u32>,
    tris: Vec<u32>,
    /// `rows[(x - x0) res + y]` is where row `(x, y)` starts in `cells`.
    rows: Vec<u32>,
}

impl SlabLists {
    /// The voxels of the slab from `x0` that `keep` accepts and the triangles `bucket`
    /// (ascending; every triangle whose overlap test visits the slab) intersect.
    fn build(
        mesh: &TriMesh,
        grid: Grid,
        x0: u32,
        bucket: &[u32],
        keep: &impl VoxelFilter,
    ) -> SlabLists {
        let res = grid.res();
        let x1 = (x0 + SLAB_VOXELS).min(res);
        // Pairs are counted into the slab's rows `(x - x0) res + y`, then each row's
        // `z << 32 | triangle` entries are sorted: cells in key order, each cell's triangles
        // ascending, without a sort of the whole slab.
        let nrows = (x1 - x0) as usize * res as usize;
        let row_of = |idx: UVec3| (idx.x - x0) as usize * res as usize + idx.y as usize;
        let mut pairs: Vec<(u32, u64)> = Vec::with_capacity(bucket.len() * 4);
        for &t in bucket {
            let tri = grid_corners(mesh, t as usize, res);
            overlapping_voxels(
                tri,
                res,
                x0..x1,
                |v| keep.keeps(v),
                |idx| {
                    pairs.push((row_of(idx) as u32, u64::from(idx.z) << 32 | u64::from(t)));
                },
            );
        }
        let (row_starts, mut sorted) =
            group_by_bucket(nrows, pairs.iter().map(|&(row, zt)| (row as usize, zt)));
        drop(pairs);
        let mut cells = Vec::new();
        let mut offsets = vec![0u32];
        let mut tris = Vec::with_capacity(sorted.len());
        // rows[(x - x0) res + y] is where row (x, y) starts in `cells`.
        let mut rows = vec![0u32; nrows + 1];
        for row in 0..nrows {
            let entries = &mut sorted[row_starts[row] as usize..row_starts[row + 1] as usize];
            entries.sort_unstable();
            let (x, y) = ((row / res as usize) as u32 + x0, (row % res as usize) as u32);
            for group in entries.chunk_by(|a, b| a >> 32 == b >> 32) {
                cells.push(UVec3::new(x, y, (group[0] >> 32) as u32));
                tris.extend(group.iter().map(|&p| p as u32));
                offsets.push(tris.len() as u32);
            }
            rows[row + 1] = cells.len() as u32;
        }
        SlabLists { x0, res, cells, offsets, tris, rows }
    }

    /// The triangles of voxel `v` of the slab.
    fn list(&self, v: usize) -> &[u32] {
        &self.tris[self.offsets[v] as usize..self.offsets[v + 1] as usize]
    }

    /// The position of voxel `idx` (in this slab) among the slab's voxels, if it is active.
    fn position(&self, idx: UVec3) -> Option<usize> {
        let row = (idx.x - self.x0) as usize * self.res as usize + idx.y as usize;
        let (a, b) = (self.rows[row] as usize, self.rows[row + 1] as usize);
        self.cells[a..b].iter().position(|c| c.z == idx.z).map(|p| a + p)
    }
}

/// The 26 neighbour offsets of a voxel with the number of axes each is offset along, fewest
/// first (faces, edges, corners), each group in `(z, y, x)` order.
const NEIGHBOURS_BY_DISTANCE: [([i32; 3], u8); 26] = {
    let mut out = [([0; 3], 0); 26];
    let mut n = 0;
    let mut axes = 1;
    while axes <= 3 {
        let mut d = 0;
        while d < 27 {
            let off = [d % 3 - 1, d / 3 % 3 - 1, d / 9 - 1];
            let count = (off[0] != 0) as u8 + (off[1] != 0) as u8 + (off[2] != 0) as u8;
            if count == axes {
                out[n] = (off, count);
                n += 1;
            }
            d += 1;
        }
        axes += 1;
    }
    out
};

/// The exact closest point of the mesh (its triangles `tris`) to the centre of active voxel
/// `idx`, from the triangles `own` that intersect it and `list_of(n)` of its active
/// neighbours `n`.
///
/// Exact without a global search: the voxel is intersected by one of its own triangles, so
/// the closest distance `d` is at most the half diagonal `h√3/2`, and every triangle closer
/// than `d` meets the ball of radius `d` around the centre, which lies inside the 3×3×3
/// voxels around it; such a triangle intersects one of those voxels, which is then active
/// and lists it. Neighbours farther than the best distance so far are skipped, so a voxel
/// whose surface passes within `h/2` of its centre reads only its own list (the order in which
/// the lists are read changes nothing but which far lists are skipped), and a triangle whose
/// plane is farther than the best so far is passed over ([`PreparedTriangles::nearest`]; igea
/// pivot-512, one thread: the closest-point tests 0.57 G → 0.41 G instructions, for 0.05 G of
/// plane tests). Ties go to the smallest triangle index, like
/// [`crate::geom::closest::MeshBvh::closest`].
fn closest_near<'a>(
    grid: Grid,
    tris: &PreparedTriangles,
    idx: UVec3,
    own: &[u32],
    list_of: impl Fn(UVec3) -> Option<&'a [u32]>,
) -> Hit {
    let h = grid.h();
    let mut nearest = tris.nearest(grid.cell_center(idx).as_vec3());
    // The own list holds each triangle once.
    for &t in own {
        nearest.offer(tris, t);
    }
    // A triangle across several of the voxels is in several lists; a second look at it could
    // not change the best hit, so it is skipped. Most voxels read no neighbour, and skip nothing.
    let mut seen: SmallVec<[u32; 32]> = SmallVec::new();
    // Neighbours nearest first: once one's box is farther than the best distance so far, so
    // are all after it. The squared distance from the centre to a neighbour's closed box is
    // h²/4 per axis the neighbour is offset along.
    let quarter = 0.25 * h * h;
    let box_dist_sq = [1.0, 2.0, 3.0].map(|axes| (quarter * axes) as f32);
    for &(off, axes) in &NEIGHBOURS_BY_DISTANCE {
        if box_dist_sq[axes as usize - 1] > nearest.best.dist_sq {
            break;
        }
        let n = idx.as_ivec3() + glam::IVec3::from(off);
        if n.min_element() < 0 || n.max_element() >= grid.res() as i32 {
            continue;
        }
        if let Some(list) = list_of(n.as_uvec3()) {
            if seen.is_empty() {
                seen.extend_from_slice(own);
            }
            for &t in list {
                if !seen.contains(&t) {
                    seen.push(t);
                    nearest.offer(tris, t);
                }
            }
        }
    }
    nearest.best
}

/// The corners of triangle `t` of `mesh` (normalized frame) in the units of the grid of
/// resolution `res`, where voxel `i` spans `[i, i + 1]`.
fn grid_corners(mesh: &TriMesh, t: usize, res: u32) -> [DVec3; 3] {
    let r = f64::from(res);
    mesh.corners(t).map(|p| (p.as_dvec3() + 0.5) * r)
}

/// The voxels that [`overlapping_voxels`] tests for the triangle `tri` (grid units): the
/// first and last index per axis of its bounding box, closed, clamped into the grid.
fn candidate_box(tri: [DVec3; 3], res: u32) -> (UVec3, UVec3) {
    let lo = tri[0].min(tri[1]).min(tri[2]);
    let hi = tri[0].max(tri[1]).max(tri[2]);
    let first = UVec3::from_array(lo.to_array().map(|x| below_index(x, res - 1)));
    let last = UVec3::from_array(hi.to_array().map(|x| floor_index(x, res - 1)));
    (first, last)
}

/// Calls `emit` for every voxel (grid of resolution `res`, `x` in `xs`) that `keep` accepts and
/// whose closed cube intersects the triangle `tri`, given in grid units (voxel `i` spans
/// `[i, i + 1]`), in `(x, y, z)` order.
pub(crate) fn overlapping_voxels(
    tri: [DVec3; 3],
    res: u32,
    xs: std::ops::Range<u32>,
    keep: impl Fn(UVec3) -> bool,
    mut emit: impl FnMut(UVec3),
) {
    let (first, last) = candidate_box(tri, res);
    let test = TriangleBox::new(tri);
    // Half-open ranges here and in `refine::row_at`: an inclusive range's iterator tests a flag
    // of its own at every step (igea, one thread: pivot-512 4.75 G → 4.73 G instructions,
    // pyramid-512 11.44 G → 11.31 G).
    for i in first.x.max(xs.start)..(last.x + 1).min(xs.end) {
        for j in first.y..last.y + 1 {
            let Some(row) = test.row(f64::from(i) + 0.5, f64::from(j) + 0.5) else {
                continue;
            };
            for k in first.z..last.z + 1 {
                let cz = f64::from(k) + 0.5;
                if keep(UVec3::new(i, j, k)) && row.overlaps(cz) {
                    emit(UVec3::new(i, j, k));
                }
            }
        }
    }
}

/// The separating-axis test of one triangle (grid units) against the unit voxels, with what
/// depends on the triangle alone computed once, and then what depends on a row of voxels
/// `(i, j, ·)` alone once per row ([`RowTest`]).
///
/// The axes `e × x`, `e × y`, `e × z` of an edge `e` have a zero component, and the products
/// with it are left out. That changes no comparison: a product of a finite coordinate with
/// zero adds a zero, which
/// changes at most the sign of a zero, and a sign of zero decides no `<` or `>`. The products
/// that are the same along a row are made once for it, and the tests that read only them
/// (the box's `x` and `y` faces, the axes `e × z`) decide the whole row; the others are the
/// same operations on the same values. So the test is the general one
/// (`tests::general_overlap`) bit for bit, at a fraction of its arithmetic.
struct TriangleBox {
    tri: [DVec3; 3],
    edges: [DVec3; 3],
    /// Per edge, the box's half width along `e × x`, `e × y` and `e × z`.
    radii: [[f64; 3]; 3],
    /// The triangle's plane normal (unnormalized) and the box's half width along it.
    normal: DVec3,
    plane_radius: f64,
}

impl TriangleBox {
    fn new(tri: [DVec3; 3]) -> TriangleBox {
        let edges = [tri[1] - tri[0], tri[2] - tri[1], tri[0] - tri[2]];
        let radii = edges.map(|e| {
            let a = e.abs();
            [0.5 * (a.z + a.y), 0.5 * (a.z + a.x), 0.5 * (a.y + a.x)]
        });
        let normal = edges[0].cross(tri[2] - tri[0]);
        let plane_radius = 0.5 * normal.abs().element_sum();
        TriangleBox { tri, edges, radii, normal, plane_radius }
    }

    /// The test along the row of voxels with centres `(cx, cy, ·)`; `None` when no voxel of
    /// the row can meet the triangle.
    ///
    /// Always inlined, as is [`RowTest::overlaps`]: left to the compiler, whether they were
    /// inlined changed with unrelated moves of code between modules (igea pivot-512, one
    /// thread: this function alone 260 M or 436 M instructions); inlined into the overlap
    /// loops, pivot-512 takes 5.04 G → 4.87 G, pyramid-512 12.01 G → 11.73 G.
    #[inline(always)]
    fn row(&self, cx: f64, cy: f64) -> Option<RowTest<'_>> {
        let vx = self.tri.map(|p| p.x - cx);
        let vy = self.tri.map(|p| p.y - cy);
        if apart(vx, 0.5) || apart(vy, 0.5) {
            return None;
        }
        for (e, r) in self.edges.iter().zip(&self.radii) {
            let p: [f64; 3] = std::array::from_fn(|n| e.y * vx[n] - e.x * vy[n]);
            if apart(p, r[2]) {
                return None;
            }
        }
        let (n, t0) = (self.normal, self.tri[0]);
        Some(RowTest {
            test: self,
            ez_vy: self.edges.map(|e| vy.map(|v| e.z * v)),
            ez_vx: self.edges.map(|e| vx.map(|v| e.z * v)),
            plane_xy: n.x * (cx - t0.x) + n.y * (cy - t0.y),
        })
    }
}

/// [`TriangleBox`] along one row of voxels: the products fixed along it.
struct RowTest<'a> {
    test: &'a TriangleBox,
    /// Per edge and corner, `e.z · v.y` and `e.z · v.x` (`v` the corner from the centre).
    ez_vy: [[f64; 3]; 3],
    ez_vx: [[f64; 3]; 3],
    /// The plane's `x` and `y` terms of `normal · (centre − corner 0)`.
    plane_xy: f64,
}

impl RowTest<'_> {
    /// Whether the closed voxel of the row with centre `z = cz` meets the triangle.
    /// Closed: a separating axis must separate strictly.
    #[inline(always)]
    fn overlaps(&self, cz: f64) -> bool {
        let t = self.test;
        let plane = self.plane_xy + t.normal.z * (cz - t.tri[0].z);
        if plane.abs() > t.plane_radius {
            return false;
        }
        let vz = t.tri.map(|p| p.z - cz);
        if apart(vz, 0.5) {
            return false;
        }
        for ((e, r), (zy, zx)) in
            t.edges.iter().zip(&t.radii).zip(self.ez_vy.iter().zip(&self.ez_vx))
        {
            let px: [f64; 3] = std::array::from_fn(|n| zy[n] - e.y * vz[n]);
            let py: [f64; 3] = std::array::from_fn(|n| e.x * vz[n] - zx[n]);
            if apart(px, r[0]) || apart(py, r[1]) {
                return false;
            }
        }
        true
    }
}

/// Whether the projections `p` of a triangle's corners on an axis all lie beyond the box's
/// half width `r` on one side, strictly: `min(p) > r || max(p) < -r`, the separating-axis
/// test as it is written, with `min` and `max` as plain comparisons (one instruction each)
/// instead of `f64::min` and `f64::max`, which pay for NaN handling at every comparison. They
/// agree on every non-NaN value but for the sign of a zero, which no comparison sees, and a
/// finite mesh in grid units gives no NaN. igea pivot-512, one thread: 5.64 G instructions
/// with `f64::min`, 5.36 G compared corner by corner, 5.10 G so.
#[inline]
fn apart(p: [f64; 3], r: f64) -> bool {
    let min = |a: f64, b: f64| if a < b { a } else { b };
    let max = |a: f64, b: f64| if a > b { a } else { b };
    (min(min(p[0], p[1]), p[2]) > r) | (max(max(p[0], p[1]), p[2]) < -r)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The separating-axis test written out for any axis: the reference of
    /// [`TriangleBox::overlaps`]. `v` is the triangle relative to the box centre.
    fn general_overlap(v: [DVec3; 3], edges: [DVec3; 3]) -> bool {
        let (mn, mx) = (v[0].min(v[1]).min(v[2]), v[0].max(v[1]).max(v[2]));
        if mn.cmpgt(DVec3::splat(0.5)).any() || mx.cmplt(DVec3::splat(-0.5)).any() {
            return false;
        }
        for e in edges {
            for axis in [DVec3::X, DVec3::Y, DVec3::Z] {
                let a = e.cross(axis);
                let p = [a.dot(v[0]), a.dot(v[1]), a.dot(v[2])];
                let (mn, mx) = (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]));
                let rad = 0.5 * a.abs().element_sum();
                if mn > rad || mx < -rad {
                    return false;
                }
            }
        }
        true
    }

    /// The row test against the general one (with the plane axis) on triangles that touch
    /// voxels at their faces, edges and corners, with edges along the axes and in the grid
    /// planes (where the left-out products are exact zeros), near misses included.
    #[test]
    fn triangle_box_equals_the_general_test() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let (mut hits, mut misses) = (0, 0);
        for n in 0..20_000 {
            // Coordinates on a grid of quarters (exact ties) or anywhere.
            let coord = |rng: &mut rand_pcg::Pcg64| {
                if n % 2 == 0 {
                    f64::from(rng.random_range(0..17)) * 0.25
                } else {
                    rng.random_range(0.0..4.0)
                }
            };
            let mut tri = [DVec3::ZERO; 3]
                .map(|_| DVec3::new(coord(&mut rng), coord(&mut rng), coord(&mut rng)));
            if n % 3 == 0 {
                // An edge along an axis and the triangle in a grid plane.
                tri[1] = tri[0] + DVec3::X * coord(&mut rng);
                tri[2].z = tri[0].z;
            }
            let test = TriangleBox::new(tri);
            let e = [tri[1] - tri[0], tri[2] - tri[1], tri[0] - tri[2]];
            for i in 0..4 {
                for j in 0..4 {
                    for k in 0..4 {
                        let c = DVec3::new(f64::from(i), f64::from(j), f64::from(k)) + 0.5;
                        let normal = e[0].cross(tri[2] - tri[0]);
                        let plane_ok =
                            normal.dot(c - tri[0]).abs() <= 0.5 * normal.abs().element_sum();
                        let want = plane_ok && general_overlap(tri.map(|p| p - c), e);
                        let got = test.row(c.x, c.y).is_some_and(|row| row.overlaps(c.z));
                        assert_eq!(got, want, "{tri:?} at {c}");
                        if want { hits += 1 } else { misses += 1 }
                    }
                }
            }
        }
        assert!(hits > 100_000 && misses > 100_000, "{hits} hits, {misses} misses");
    }

    /// Brute force: every voxel of the bounding grid against the SAT with all 13 axes.
    fn brute(tri: [DVec3; 3], res: u32) -> Vec<UVec3> {
        let mut out = Vec::new();
        for i in 0..res {
            for j in 0..res {
                for k in 0..res {
                    let c = DVec3::new(f64::from(i), f64::from(j), f64::from(k)) + 0.5;
                    let v = tri.map(|p| p - c);
                    let n = (tri[1] - tri[0]).cross(tri[2] - tri[0]);
                    let plane_ok = n.dot(v[0]).abs() <= 0.5 * n.abs().element_sum();
                    let e = [tri[1] - tri[0], tri[2] - tri[1], tri[0] - tri[2]];
                    if plane_ok && general_overlap(v, e) {
                        out.push(UVec3::new(i, j, k));
                    }
                }
            }
        }
        out
    }

    #[test]
    fn overlap_matches_brute_force_and_touching_counts() {
        let tris = [
            [DVec3::new(0.3, 0.2, 0.1), DVec3::new(5.7, 1.1, 2.2), DVec3::new(2.2, 6.3, 4.9)],
            // Lies exactly on the grid plane z = 3: both layers touch it.
            [DVec3::new(1.5, 1.5, 3.0), DVec3::new(4.5, 1.5, 3.0), DVec3::new(1.5, 4.5, 3.0)],
            [DVec3::new(2.0, 2.0, 2.0), DVec3::new(2.1, 2.0, 2.0), DVec3::new(2.0, 2.1, 2.05)],
        ];
        for tri in tris {
            let mut fast = Vec::new();
            overlapping_voxels(tri, 8, 0..8, |_| true, |v| fast.push(v));
            fast.sort_by_key(|v| pack(*v));
            let mut slow = brute(tri, 8);
            slow.sort_by_key(|v| pack(*v));
            assert_eq!(fast, slow);
        }
        let mut on_plane = Vec::new();
        overlapping_voxels(tris[1], 8, 0..8, |_| true, |v| on_plane.push(v.z));
        assert!(on_plane.contains(&2) && on_plane.contains(&3));
        // The corner voxel (1,1,1) touches the point (2,2,2) only at its corner, and counts.
        let mut at_corner = Vec::new();
        overlapping_voxels(tris[2], 8, 0..8, |_| true, |v| at_corner.push(v));
        assert!(at_corner.contains(&UVec3::new(1, 1, 1)));
    }

    /// The reference of the slab passes: every `(voxel, triangle)` pair of the grid sorted at once.
    fn sorted_pairs(mesh: &TriMesh, grid: Grid, keep: impl Fn(UVec3) -> bool) -> ActiveVoxels {
        let mut pairs: Vec<(u64, u32)> = Vec::new();
        for t in 0..mesh.triangles.len() {
            let tri = grid_corners(mesh, t, grid.res());
            overlapping_voxels(tri, grid.res(), 0..grid.res(), &keep, |idx| {
                pairs.push((pack(idx), t as u32));
            });
        }
        pairs.sort_unstable();
        let mut keys = Vec::new();
        let mut offsets = vec![0u32];
        let mut tris = Vec::with_capacity(pairs.len());
        for group in pairs.chunk_by(|a, b| a.0 == b.0) {
            keys.push(group[0].0);
            tris.extend(group.iter().map(|p| p.1));
            offsets.push(tris.len() as u32);
        }
        let index = CellIndex::new(grid.res(), &keys);
        ActiveVoxels { grid, keys, offsets, tris, index }
    }

    /// `n` random triangles of sides up to about `size` in the unit cube, every `every`-th laid
    /// on the nearest grid plane `z = k / planes`.
    fn soup(seed: u64, n: u32, size: f32, planes: f32, every: u32) -> TriMesh {
        use crate::geom::closest::test_meshes::{in_cube, rng};
        let mut r = rng(seed);
        let mut soup = TriMesh::default();
        for t in 0..n {
            let a = in_cube(&mut r, 0.45);
            let tri = [a, a + in_cube(&mut r, size), a + in_cube(&mut r, size)];
            let z = (a.z * planes).round() / planes;
            let on_plane = t % every == 0;
            soup.positions.extend(tri.map(|p| if on_plane { Vec3::new(p.x, p.y, z) } else { p }));
            soup.triangles.push([3 * t, 3 * t + 1, 3 * t + 2]);
        }
        soup
    }

    /// The slab passes equal the reference (every pair sorted at once, lists, `closest_hit`):
    /// same keys and lists, same hits bit for bit, on real meshes, on a soup of random triangles with
    /// faces on grid planes, at resolutions below, at and off the slab size, with a filter.
    #[test]
    fn slab_hits_equal_the_reference() {
        use crate::geom::closest::test_meshes::shared_obj;
        // Every third triangle on a grid plane of every resolution below (a power of two
        // times 1/64).
        let soup = soup(7, 300, 0.05, 64.0, 3);
        let meshes = [("spot", shared_obj("spot.obj")), ("soup", soup)];
        for (name, mesh) in &meshes {
            let tris = PreparedTriangles::new(mesh);
            for res in [5u32, 8, 37, 64] {
                let grid = Grid::new(res).expect("grid");
                let filters: [&(dyn Fn(UVec3) -> bool + Sync); 2] =
                    [&|_| true, &|v: UVec3| !(v.x / 3 + v.y / 2 + v.z).is_multiple_of(4)];
                for (f, keep) in filters.iter().enumerate() {
                    let reference = sorted_pairs(mesh, grid, keep);
                    let lists = ActiveVoxels::find_where(mesh, grid, keep);
                    assert_eq!(
                        (&lists.keys, &lists.offsets, &lists.tris),
                        (&reference.keys, &reference.offsets, &reference.tris),
                        "{name} at {res}, filter {f}"
                    );
                    let fast = ActiveHits::find_where(mesh, &tris, grid, keep);
                    let slow = ActiveHits::from_active(&reference, &tris);
                    assert!(!slow.is_empty(), "{name} at {res}");
                    assert_eq!(fast.keys, slow.keys, "{name} at {res}, filter {f}");
                    for (v, (a, b)) in fast.hits.iter().zip(&slow.hits).enumerate() {
                        assert_eq!(
                            (a.point.to_array().map(f32::to_bits), a.triangle, a.feature),
                            (b.point.to_array().map(f32::to_bits), b.triangle, b.feature),
                            "{name} at {res}, filter {f}, voxel {v}"
                        );
                    }
                }
            }
        }
    }

    /// Every active voxel's hit is the closest point of the whole mesh to its centre, as a
    /// search of every triangle finds it ([`crate::geom::closest::MeshBvh::closest`], equal to
    /// a brute-force scan): the same point, triangle, feature and distance, bit for bit. On a
    /// real mesh, the soup, and a cube on grid planes, where the centres on a face's diagonal
    /// and beside its edges are as far from two triangles (ties, in planes as far as the hit).
    #[test]
    fn hits_are_the_closest_points_of_the_whole_mesh() {
        use crate::geom::closest::test_meshes::shared_obj;
        use crate::geom::closest::{MeshBvh, closest_on_triangle};
        // The unit cube moved onto the grid planes ±0.25 of every resolution below.
        let mut cube = crate::io::tests::cube();
        cube.positions.iter_mut().for_each(|p| *p = *p * 0.5 - 0.25);
        let soup = soup(5, 300, 0.05, 64.0, 3);
        let mut ties = 0;
        for (name, mesh) in [("spot", shared_obj("spot.obj")), ("soup", soup), ("cube", cube)] {
            let tris = PreparedTriangles::new(&mesh);
            let bvh = MeshBvh::build(&mesh);
            for res in [8u32, 12, 37, 64] {
                let grid = Grid::new(res).expect("grid");
                let found = ActiveHits::find_where(&mesh, &tris, grid, |_| true);
                assert!(!found.is_empty(), "{name} at {res}");
                for (&key, hit) in found.keys.iter().zip(&found.hits) {
                    let c = grid.cell_center(unpack(key)).as_vec3();
                    let want = bvh.closest(c, f32::INFINITY).expect("a hit");
                    let bits = |h: &Hit| {
                        (h.point.to_array().map(f32::to_bits), h.triangle, h.feature, h.dist_sq)
                    };
                    assert_eq!(bits(hit), bits(&want), "{name} at {res}, voxel {key}");
                    if name == "cube" {
                        let equal = (0..mesh.triangles.len()).filter(|&t| {
                            let (p, _) = closest_on_triangle(c, mesh.corners(t));
                            (p - c).length_squared() == want.dist_sq
                        });
                        ties += usize::from(equal.count() > 1);
                    }
                }
            }
        }
        assert!(ties > 100, "{ties} ties");
    }

    /// The counts per block are the reference's active voxels counted per block, for blocks
    /// of 1, 4, 5 and 8 voxels (slabs as thick; rows of 8 to 64 bits, 40 across words), on a
    /// real mesh and on the soup with faces on grid planes, where touching counts on both sides.
    #[test]
    fn block_counts_equal_the_reference_voxels() {
        use crate::geom::closest::test_meshes::shared_obj;
        let soup = soup(11, 200, 0.08, 32.0, 2);
        for (name, mesh) in [("spot", shared_obj("spot.obj")), ("soup", soup)] {
            for (res, block) in [(8u32, 1u32), (32, 4), (64, 8), (64, 4), (40, 5)] {
                let grid = Grid::new(res).expect("grid");
                let n = res / block;
                let mut expected = vec![0u32; (n as usize).pow(3)];
                for &k in &sorted_pairs(&mesh, grid, |_| true).keys {
                    let b = unpack(k) / block;
                    expected[((b.x * n + b.y) * n + b.z) as usize] += 1;
                }
                assert!(expected.iter().any(|&c| c > 0), "{name} at {res}");
                assert_eq!(active_counts(&mesh, grid, block), expected, "{name} {res}/{block}");
            }
        }
    }
}
