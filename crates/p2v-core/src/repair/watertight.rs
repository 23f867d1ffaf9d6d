//! Watertight conversion: any triangle mesh or soup → a closed, consistently oriented surface
//! that encloses it, by unsigned distance, a flood fill of the outside and sparse marching
//! cubes on a grid of resolution `R` (the preprocessing of the paper's §4, after Dora, Chen et
//! al. 2025: UDF → flood fill → SDF → marching cubes; the paper then keeps the largest
//! component, we keep every outer one by default).
//!
//! Input: a mesh in any frame (cleaned or not; holes, open parts, duplicated faces, flipped or
//! inconsistent winding and self-intersections are all fine). Output: a mesh in the same frame.
//! Internally the mesh is normalized into `[-0.5, 0.5]³` with a margin of `offset + 2` voxels,
//! just enough room for the band on every side, so the mesh spans the grid almost fully.
//!
//! **Field.** With `h = 1/R` and the offset `τ = offset · h` (`offset` in `(1/2, 4]` voxels,
//! default 3/4), a grid vertex is *near* when its unsigned distance `u` to the mesh is below
//! `τ`, else *far*. The far vertices reached from the grid's border by a flood fill along grid
//! edges are *outside*; far vertices the fill does not reach (closed cavities, the inside of a
//! closed part) are *enclosed*. The signed field is `u − τ` at near and outside vertices
//! (negative near, positive outside) and `−h` at enclosed ones, which never share a grid edge
//! with an outside vertex, so only their sign matters. Its zero set is the outer sheet of the
//! `τ`-offset of the mesh. Values are kept at least [`CLEARANCE`]` · h` away from zero, so no
//! surface vertex lands on a grid vertex (no zero-area triangles); this moves the surface by at
//! most that much.
//!
//! **Band.** Unsigned distances are computed only in a narrow band: at the grid vertices within
//! `τ + h` of the mesh, beyond which a vertex shares no edge with a near one and only its sign
//! matters. The pass is triangle-driven: each triangle visits the vertices of its bounding box
//! grown by `τ + h` and lowers their distances, in slabs of a few vertex planes along `x` whose
//! distances fit a small dense array and come out in key order, so no search tree, hash map or
//! sort is needed, and the minimum over triangles does not depend on the order (nor the thread
//! count) they come in. The flood fill needs no
//! distances at all: the far vertices of each grid row form runs between its near vertices, a
//! row without near vertices is one run that touches the border, and runs of neighbouring rows
//! that share a `k` are joined (union-find), so its cost is linear in the near vertices, not in
//! `R³`.
//!
//! **Why it is closed.** The leak-proof condition is `τ > h/2`: a grid edge that crosses the
//! surface has an endpoint within `h/2` of it, so no flood path crosses the surface. Marching
//! cubes runs on the cells around the near vertices; a sign change needs a near vertex (outside
//! and enclosed vertices never share an edge, nor a face whose other two corners are far), so
//! every cell across a sign-changing face is meshed and the surface has no boundary edges.
//!
//! **What happens to real meshes.**
//! - Closed meshes come back offset outward by `τ` (plus the marching-cubes facets); cavities
//!   and inner structures (the parts inside another part) are filled: only the outer sheet stays.
//! - Holes narrower than about `2τ` are closed over; wider openings let the fill in, and the
//!   open walls become solid shells `2τ` thicker than the walls (a cup stays a cup).
//! - Open surfaces (a sheet, a Möbius strip) become closed slabs of thickness about `2τ`.
//! - Thin parts: anything thinner than `2τ` becomes a solid of thickness about `2τ`; parts closer
//!   to each other than `2τ` merge; features finer than `h` are lost, as in any grid method.
//! - Separate parts give separate components: [`Components::All`] (default) keeps them all,
//!   [`Components::Largest`] (the paper's rule) the one with the most triangles. Every
//!   component is an outer surface, since only the boundary of the flooded outside is meshed:
//!   an asset of several parts (wheels beside a body) loses none, and parts inside another
//!   part are gone either way.
//!
//! Cost: one triangle-driven pass of `O(T (e + τ + h)³ / h³)` point-triangle distances for `T`
//! triangles of extent `e` (most vertices far from a triangle's plane are rejected by one dot
//! product), the flood fill and sparse marching cubes on the band; parallel and deterministic.

use glam::{DVec3, UVec3, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::decode::field::Field;
use crate::decode::mc::sparse_mc;
use crate::error::{Error, Result};
pub use crate::format::Components;
use crate::format::WatertightRecord;
use crate::geom::closest::PreparedTriangles;
use crate::geom::grid::{CellIndex, Grid, KEY_BITS, MAX_RESOLUTION, pack, unpack};
use crate::geom::mesh::{TriMesh, UnionFind};
use crate::geom::normalize::Normalization;
use crate::limits::{MemoryLimit, watertight_bytes};

/// Smallest conversion resolution: below it the margin of `offset + 2` voxels leaves no room
/// for the mesh.
pub const MIN_RESOLUTION: u32 = 16;

/// Largest offset, in voxels: the band grows as `offset³`, and beyond a few voxels a coarser
/// grid does the same job for less.
pub const MAX_OFFSET: f64 = 4.0;

/// Smallest magnitude of a field value, as a fraction of `h` (see the module docs).
pub const CLEARANCE: f32 = 1e-3;

/// Options of [`make_watertight`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WatertightOptions {
    /// Grid resolution of the conversion, `MIN_RESOLUTION..=MAX_RESOLUTION`.
    pub res: u32,
    /// Distance `τ` of the output surface from the input, in voxels of that grid, in
    /// `(0.5, MAX_OFFSET]`.
    pub offset: f64,
    /// Which components to keep.
    pub components: Components,
}

impl Default for WatertightOptions {
    fn default() -> Self {
        WatertightOptions { res: 512, offset: 0.75, components: Components::All }
    }
}

impl From<WatertightOptions> for WatertightRecord {
    fn from(o: WatertightOptions) -> WatertightRecord {
        let WatertightOptions { res, offset, components } = o;
        WatertightRecord { res, offset, components }
    }
}

/// The offset of [`WatertightOptions::for_tokens`], in voxels of the token grid.
pub const TOKEN_OFFSET: f64 = 1.5;

impl WatertightOptions {
    /// The conversion before encoding tokens whose finest level is `r_max`: with an offset of
    /// [`TOKEN_OFFSET`] voxels of the token grid, so that no part of the converted surface is
    /// thinner than 3 token voxels, on a grid of half the tokens' resolution (at least
    /// [`MIN_RESOLUTION`]). Thinner slabs (open sheets, thin walls) put both of their faces
    /// into one voxel, which holds one plane: measured on the shared meshes at 256, an offset
    /// of 0.75 voxels left decodes with holes (ADIS16480.STL 474 boundary edges, suzanne.obj
    /// 74, cycloidal.ply 5745), 1.5 left none. The half grid keeps that thickness at a quarter
    /// of the converted triangles: on `counter.unitsmm.STL` (84k triangles) at 512,
    /// `encode --watertight` took 4.9 s and 638 MB on the token grid, 1.8 s and 214 MB on the
    /// half grid, for a decode 1 % farther from the input (p2s 2.97e-3 → 3.01e-3, F@0.01
    /// 0.988 → 0.987; the offset is most of that distance).
    pub fn for_tokens(r_max: u32) -> WatertightOptions {
        let res = (r_max / 2).clamp(MIN_RESOLUTION, MAX_RESOLUTION);
        WatertightOptions {
            res,
            offset: TOKEN_OFFSET * f64::from(res) / f64::from(r_max.max(1)),
            components: Components::All,
        }
    }

    /// The conversion before encoding tokens of the levels `levels` (ascending). A block of the
    /// coarsest level holds one plane per coarse voxel, so the thinnest part must span 3 of
    /// *those*: an offset of [`TOKEN_OFFSET`] voxels of the coarsest grid. Offsets that large
    /// are cheaper on a coarser conversion grid (see [`MAX_OFFSET`]): the conversion runs at
    /// twice the coarsest resolution (at most the finest) with an offset of twice
    /// [`TOKEN_OFFSET`]. One level is [`WatertightOptions::for_tokens`]. Measured with
    /// pyramid-512: the conversion of [`WatertightOptions::for_tokens`]`(512)` left decodes with
    /// holes (ADIS16480.STL 24 boundary edges, bunny.ply 702).
    pub fn for_levels(levels: &[u32]) -> WatertightOptions {
        let (r_min, r_max) = match levels {
            [] => return WatertightOptions::for_tokens(MIN_RESOLUTION),
            [r] => return WatertightOptions::for_tokens(*r),
            [first, .., last] => (*first, *last),
        };
        let res = (2 * r_min).min(r_max).clamp(MIN_RESOLUTION, MAX_RESOLUTION);
        WatertightOptions {
            res,
            offset: TOKEN_OFFSET * f64::from(res) / f64::from(r_min),
            components: Components::All,
        }
    }

    /// Rejects out-of-range options.
    pub fn validate(&self) -> Result<()> {
        if !(MIN_RESOLUTION..=MAX_RESOLUTION).contains(&self.res) {
            return Err(Error::options(format!(
                "watertight resolution {} is out of range: use {MIN_RESOLUTION}..={MAX_RESOLUTION}",
                self.res
            )));
        }
        if !(self.offset > 0.5 && self.offset <= MAX_OFFSET) {
            return Err(Error::options(format!(
                "watertight offset {} voxels is out of range: use more than 0.5 (or the outside \
                 leaks through the surface) and at most {MAX_OFFSET}",
                self.offset
            )));
        }
        Ok(())
    }
}

/// What [`make_watertight`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct WatertightStats {
    /// Grid vertices within `τ + h` of the mesh, whose distances were computed.
    pub band_vertices: usize,
    /// Grid vertices within the offset of the mesh.
    pub near_vertices: usize,
    /// Far vertices of the meshed cells that the flood fill did not reach (inside a closed part
    /// or a cavity).
    pub enclosed_vertices: usize,
    /// Cells marching cubes ran on.
    pub meshed_cells: usize,
    /// Connected components of the surface before [`Components`] chose.
    pub components: usize,
    /// Components dropped. Best: 0.
    pub dropped_components: usize,
    /// Triangles in those.
    pub dropped_triangles: usize,
}

/// A watertight surface and how it was made.
#[derive(Debug, Clone)]
pub struct Watertight {
    /// The closed surface, in the input's frame.
    pub mesh: TriMesh,
    /// What the conversion did.
    pub stats: WatertightStats,
}

/// Converts `mesh` (any frame) into a closed surface around it (module docs).
///
/// Fails on an invalid mesh or options, with [`crate::ErrorKind::ResourceLimit`] before any
/// work when the estimate ([`watertight_bytes`]) is over `limit`, and when nothing is left of
/// the surface (a mesh whose every part is far below one voxel).
pub fn make_watertight(
    mesh: &TriMesh,
    opts: &WatertightOptions,
    limit: MemoryLimit,
) -> Result<Watertight> {
    mesh.validate()?;
    opts.validate()?;
    let grid = Grid::new(opts.res)?;
    let h = grid.h();
    let normalization = Normalization::fit(mesh, (opts.offset + 2.0) * h)?;
    let unit_area = mesh.area() * normalization.scale * normalization.scale;
    limit.check(
        watertight_bytes(unit_area, mesh.triangles.len(), opts.res, opts.offset),
        &format!("a watertight conversion at resolution {}", opts.res),
    )?;
    let unit = normalization.apply(mesh);

    let tau = (opts.offset * h) as f32;
    let band = Band::find(&unit, grid, opts.offset * h + h);
    let near: Vec<u64> =
        band.keys.iter().zip(&band.dist).filter(|&(_, &u)| u < tau).map(|(&v, _)| v).collect();
    let runs = FarRuns::flood(&near, grid.res());
    let cells = cells_around(&near, grid.res());

    let clearance = CLEARANCE * h as f32;
    let enclosed = -(h as f32);
    let field = Field::from_fn(grid, cells, |v| {
        let u = band.distance(v);
        if u < tau {
            (u - tau).min(-clearance)
        } else if runs.is_outside(v) {
            if u.is_finite() { (u - tau).max(clearance) } else { h as f32 }
        } else {
            enclosed
        }
    });
    let enclosed_vertices = field.values.iter().filter(|&&x| x == enclosed).count();
    let surface = sparse_mc(&field).mesh;
    let (kept, components, dropped) = keep_components(&surface, opts.components);
    if kept.triangles.is_empty() {
        return Err(Error::mesh(format!(
            "the watertight surface at resolution {} is empty: no grid vertex lies within {} \
             voxels of the mesh",
            opts.res, opts.offset
        )));
    }
    let stats = WatertightStats {
        band_vertices: band.keys.len(),
        near_vertices: near.len(),
        enclosed_vertices,
        meshed_cells: field.cells.len(),
        components,
        dropped_components: dropped.0,
        dropped_triangles: dropped.1,
    };
    Ok(Watertight { mesh: normalization.unapply(&kept), stats })
}

/// Vertex planes per slab of [`Band::find`]: a slab's dense array covers the box of its
/// triangles, so thin slabs keep it small, and there are still about `res / 4` of them to share
/// among the threads.
const SLAB: u32 = 4;

/// The grid vertices within some reach of the mesh with their unsigned distances (module docs).
struct Band {
    /// Vertex keys, ascending.
    keys: Vec<u64>,
    /// Distance per vertex, normalized units.
    dist: Vec<f32>,
    index: CellIndex,
}

impl Band {
    /// The vertices of `grid` within `reach` (normalized units, with a relative slack of
    /// `1e-3` so that rounding cannot drop a vertex at the edge of the band) of `unit`.
    fn find(unit: &TriMesh, grid: Grid, reach: f64) -> Band {
        let res = grid.res();
        let r = f64::from(res);
        let reach_sq = (reach * reach * (1.0 + 1e-3)) as f32;
        // Boxes and plane cuts grown past the reach, so that the rounding of vertex positions and
        // plane distances cannot leave out a vertex whose rounded distance is within it.
        let grow = reach * 1.01;
        let h = grid.h();
        let boxes: Vec<[UVec3; 2]> = (0..unit.triangles.len())
            .into_par_iter()
            .map(|t| {
                let c = unit.corners(t).map(Vec3::as_dvec3);
                let to_grid = |p: DVec3| ((p + 0.5) * r).clamp(DVec3::ZERO, DVec3::splat(r));
                let lo = to_grid(c[0].min(c[1]).min(c[2]) - grow).ceil();
                let hi = to_grid(c[0].max(c[1]).max(c[2]) + grow).floor();
                [lo.as_uvec3(), hi.as_uvec3()]
            })
            .collect();
        // The triangles of each slab, CSR, ascending within a slab.
        let slabs = (res + 1).div_ceil(SLAB) as usize;
        let slabs_of = |b: &[UVec3; 2]| (b[0].x / SLAB) as usize..=(b[1].x / SLAB) as usize;
        let mut first = vec![0u32; slabs + 1];
        for b in &boxes {
            for s in slabs_of(b) {
                first[s + 1] += 1;
            }
        }
        for s in 0..slabs {
            first[s + 1] += first[s];
        }
        let mut members = vec![0u32; first[slabs] as usize];
        let mut fill = first.clone();
        for (t, b) in boxes.iter().enumerate() {
            for s in slabs_of(b) {
                members[fill[s] as usize] = t as u32;
                fill[s] += 1;
            }
        }

        let tris = PreparedTriangles::new(unit);
        // Vertex coordinates per index, as `Grid::vertex_pos` rounds them.
        let pos: Vec<f32> = (0..=res).map(|i| (f64::from(i) * h - 0.5) as f32).collect();
        let parts: Vec<(Vec<u64>, Vec<f32>)> = (0..slabs)
            .into_par_iter()
            .map(|s| {
                let members = &members[first[s] as usize..first[s + 1] as usize];
                let Some(&t0) = members.first() else {
                    return (Vec::new(), Vec::new());
                };
                let x0 = s as u32 * SLAB;
                let x1 = (x0 + SLAB - 1).min(res);
                let [mut lo, mut hi] = boxes[t0 as usize];
                for &t in members {
                    lo = lo.min(boxes[t as usize][0]);
                    hi = hi.max(boxes[t as usize][1]);
                }
                let (ny, nz) = ((hi.y - lo.y + 1) as usize, (hi.z - lo.z + 1) as usize);
                let mut best = vec![f32::INFINITY; SLAB as usize * ny * nz];
                for &t in members {
                    let [mut a, mut b] = boxes[t as usize];
                    (a.x, b.x) = (a.x.max(x0), b.x.min(x1));
                    // Rows along the normal's largest axis `w`, each cut to the vertices within
                    // the reach of the plane (at most `2 √3 reach / h + 1` of them): the box of a
                    // large or slanted triangle is mostly far from it.
                    let (n, on_plane) = tris.plane(t);
                    let n = n.as_dvec3();
                    let w = if n.z.abs() >= n.x.abs().max(n.y.abs()) {
                        2
                    } else if n.y.abs() >= n.x.abs() {
                        1
                    } else {
                        0
                    };
                    let (p, q) = ((w + 1) % 3, (w + 2) % 3);
                    let coord = |i: u32| f64::from(i) * h - 0.5;
                    let offset = n.dot(on_plane.as_dvec3());
                    let c = unit.corners(t as usize).map(Vec3::as_dvec3);
                    let index = |e: f64| (e + 0.5) * r;
                    for i in a[p]..=b[p] {
                        // A vertex within the reach of a point of the triangle is within it along
                        // `p` and `q` too: only the part of the triangle in the strip of `p`
                        // within the reach of the vertex bounds its `q` (a sliver's box is
                        // mostly empty).
                        let (s0, s1) = (coord(i) - grow, coord(i) + grow);
                        let (mut q_lo, mut q_hi) = (f64::INFINITY, f64::NEG_INFINITY);
                        for m in 0..3 {
                            let (u, v) = (c[m], c[(m + 1) % 3]);
                            if (s0..=s1).contains(&u[p]) {
                                (q_lo, q_hi) = (q_lo.min(u[q]), q_hi.max(u[q]));
                            }
                            for s in [s0, s1] {
                                if (u[p] - s) * (v[p] - s) <= 0.0 && u[p] != v[p] {
                                    let at = u[q] + (s - u[p]) / (v[p] - u[p]) * (v[q] - u[q]);
                                    (q_lo, q_hi) = (q_lo.min(at), q_hi.max(at));
                                }
                            }
                        }
                        let j0 = index(q_lo - grow).ceil().max(f64::from(a[q]));
                        let j1 = index(q_hi + grow).floor().min(f64::from(b[q]));
                        if j0 > j1 {
                            continue;
                        }
                        for j in j0 as u32..=j1 as u32 {
                            let (k0, k1) = if n[w] == 0.0 {
                                (a[w], b[w])
                            } else {
                                let rest = n[p] * coord(i) + n[q] * coord(j) - offset;
                                let (e0, e1) = ((-grow - rest) / n[w], (grow - rest) / n[w]);
                                let (lo_w, hi_w) = (f64::from(a[w]), f64::from(b[w]));
                                let k0 = index(e0.min(e1)).ceil().clamp(lo_w, hi_w + 1.0);
                                let k1 = index(e0.max(e1)).floor().clamp(lo_w - 1.0, hi_w);
                                if k0 > k1 {
                                    continue;
                                }
                                (k0 as u32, k1 as u32)
                            };
                            let mut v = UVec3::ZERO;
                            (v[p], v[q]) = (i, j);
                            for k in k0..=k1 {
                                v[w] = k;
                                let qp = Vec3::new(
                                    pos[v.x as usize],
                                    pos[v.y as usize],
                                    pos[v.z as usize],
                                );
                                let d = (qp - tris.closest(t, qp).0).length_squared();
                                let slot = ((v.x - x0) as usize * ny + (v.y - lo.y) as usize) * nz
                                    + (v.z - lo.z) as usize;
                                best[slot] = best[slot].min(d);
                            }
                        }
                    }
                }
                let mut keys = Vec::new();
                let mut dist = Vec::new();
                for (i, &d) in best.iter().enumerate() {
                    if d <= reach_sq {
                        let (x, y, z) = (i / (ny * nz), (i / nz) % ny, i % nz);
                        let v = UVec3::new(x0 + x as u32, lo.y + y as u32, lo.z + z as u32);
                        keys.push(pack(v));
                        dist.push(d.sqrt());
                    }
                }
                (keys, dist)
            })
            .collect();
        let keys: Vec<u64> = parts.iter().flat_map(|p| p.0.iter().copied()).collect();
        let dist = parts.iter().flat_map(|p| p.1.iter().copied()).collect();
        let index = CellIndex::new(res + 1, &keys);
        Band { keys, dist, index }
    }

    /// The distance of vertex `v`, infinite outside the band.
    fn distance(&self, v: UVec3) -> f32 {
        self.index.find(&self.keys, v).map_or(f32::INFINITY, |i| self.dist[i])
    }
}

/// The cells (grid of resolution `res`) that have one of the `near` vertices (sorted keys) as a
/// corner, sorted: an 8-way merge of the lists `near − δ`, each sorted because `near` is.
fn cells_around(near: &[u64], res: u32) -> Vec<u64> {
    let deltas: [UVec3; 8] = std::array::from_fn(|c| {
        let c = c as u32;
        UVec3::new(c & 1, (c >> 1) & 1, c >> 2)
    });
    let cell = |d: usize, v: u64| {
        let cell = unpack(v).checked_sub(deltas[d])?;
        (cell.max_element() < res).then(|| pack(cell))
    };
    let mut heads = [0usize; 8];
    let mut cells = Vec::with_capacity(2 * near.len());
    loop {
        let mut min = u64::MAX;
        for (d, head) in heads.iter_mut().enumerate() {
            // Skip the vertices whose cell across `δ` falls off the grid.
            while *head < near.len() && cell(d, near[*head]).is_none() {
                *head += 1;
            }
            if let Some(c) = near.get(*head).and_then(|&v| cell(d, v)) {
                min = min.min(c);
            }
        }
        if min == u64::MAX {
            return cells;
        }
        cells.push(min);
        for (d, head) in heads.iter_mut().enumerate() {
            if near.get(*head).and_then(|&v| cell(d, v)) == Some(min) {
                *head += 1;
            }
        }
    }
}

/// The far vertices of the vertex grid `{0..=res}³` as runs along `k` between the near vertices
/// of each row `(i, j)`, and which runs the flood fill from the border reaches (module docs).
struct FarRuns {
    res: u32,
    /// Row keys `i << KEY_BITS | j` of the rows that hold near vertices, ascending.
    rows: Vec<u64>,
    /// The runs of `rows[r]` are `runs[first[r]..first[r + 1]]`.
    first: Vec<u32>,
    /// Far runs `[k0, k1]`, inclusive, ascending within a row.
    runs: Vec<[u32; 2]>,
    /// Per run, whether the flood fill reaches it.
    outside: Vec<bool>,
}

impl FarRuns {
    /// Runs of the far vertices around `near` (sorted vertex keys) and the flood fill over them.
    fn flood(near: &[u64], res: u32) -> FarRuns {
        let mut rows = Vec::new();
        let mut first = vec![0u32];
        let mut runs = Vec::new();
        for row in near.chunk_by(|a, b| a >> KEY_BITS == b >> KEY_BITS) {
            rows.push(row[0] >> KEY_BITS);
            let mut k0 = 0;
            for &v in row {
                let k = unpack(v).z;
                if k > k0 {
                    runs.push([k0, k - 1]);
                }
                k0 = k + 1;
            }
            if k0 <= res {
                runs.push([k0, res]);
            }
            first.push(runs.len() as u32);
        }
        let out = runs.len() as u32;
        let mut sets = UnionFind::new(runs.len() + 1);
        let row_of = |key: u64| rows.binary_search(&key).ok();
        for (r, &key) in rows.iter().enumerate() {
            let (i, j) = ((key >> KEY_BITS) as u32, (key & ((1 << KEY_BITS) - 1)) as u32);
            let mine = first[r]..first[r + 1];
            let on_border = i == 0 || j == 0 || i == res || j == res;
            for run in mine.clone() {
                let [k0, k1] = runs[run as usize];
                if on_border || k0 == 0 || k1 == res {
                    sets.union(run, out);
                }
            }
            let neighbours = [
                (i > 0).then(|| key - (1 << KEY_BITS)),
                (i < res).then(|| key + (1 << KEY_BITS)),
                (j > 0).then(|| key - 1),
                (j < res).then(|| key + 1),
            ];
            for n in neighbours.into_iter().flatten() {
                let Some(q) = row_of(n) else {
                    // A row without near vertices is all far and reaches the border at k = 0.
                    for run in mine.clone() {
                        sets.union(run, out);
                    }
                    continue;
                };
                let (mut a, mut b) = (mine.start, first[q]);
                while a < mine.end && b < first[q + 1] {
                    let ([a0, a1], [b0, b1]) = (runs[a as usize], runs[b as usize]);
                    if a0 <= b1 && b0 <= a1 {
                        sets.union(a, b);
                    }
                    if a1 < b1 {
                        a += 1;
                    } else {
                        b += 1;
                    }
                }
            }
        }
        let root = sets.find(out);
        let outside = (0..out).map(|run| sets.find(run) == root).collect();
        FarRuns { res, rows, first, runs, outside }
    }

    /// Whether far vertex `v` is reached from the border (`false` for a near vertex).
    fn is_outside(&self, v: UVec3) -> bool {
        if v.x > self.res || v.y > self.res || v.z > self.res {
            return true;
        }
        let key = (u64::from(v.x) << KEY_BITS) | u64::from(v.y);
        let Ok(r) = self.rows.binary_search(&key) else {
            return true;
        };
        let row = self.first[r] as usize..self.first[r + 1] as usize;
        let runs = &self.runs[row.clone()];
        let at = runs.partition_point(|run| run[1] < v.z);
        runs.get(at).is_some_and(|run| run[0] <= v.z) && self.outside[row.start + at]
    }
}

/// The components of `mesh` chosen by `which`, the number of components, and the (components,
/// triangles) dropped. Components join triangles through shared vertices.
fn keep_components(mesh: &TriMesh, which: Components) -> (TriMesh, usize, (usize, usize)) {
    let mut sets = UnionFind::new(mesh.positions.len());
    for t in &mesh.triangles {
        sets.union(t[0], t[1]);
        sets.union(t[0], t[2]);
    }
    let roots: Vec<u32> = mesh.triangles.iter().map(|t| sets.find(t[0])).collect();
    let mut sizes = vec![0usize; mesh.positions.len()];
    for &r in &roots {
        sizes[r as usize] += 1;
    }
    let components = sizes.iter().filter(|&&s| s > 0).count();
    let keep_root = match which {
        Components::All => None,
        // Ties go to the smallest root, i.e. the component met first in grid order.
        Components::Largest => {
            sizes.iter().enumerate().max_by_key(|&(r, &s)| (s, std::cmp::Reverse(r))).map(|x| x.0)
        }
    };
    let Some(keep_root) = keep_root.filter(|_| components > 1) else {
        return (mesh.clone(), components, (0, 0));
    };
    let mut new_index = vec![u32::MAX; mesh.positions.len()];
    let mut kept = TriMesh::default();
    for (t, &r) in mesh.triangles.iter().zip(&roots) {
        if r as usize != keep_root {
            continue;
        }
        kept.triangles.push(t.map(|v| {
            if new_index[v as usize] == u32::MAX {
                new_index[v as usize] = kept.positions.len() as u32;
                kept.positions.push(mesh.positions[v as usize]);
            }
            new_index[v as usize]
        }));
    }
    let dropped = (components - 1, mesh.triangles.len() - kept.triangles.len());
    (kept, components, dropped)
}

#[cfg(test)]
mod tests {
    use glam::Vec3;

    use super::*;

    /// The cube `[0, 1]³` as 12 outward triangles, without the faces listed in `open`
    /// (0: x = 0, 1: x = 1, 2: y = 0, 3: y = 1, 4: z = 0, 5: z = 1).
    fn cube_without(open: &[usize]) -> TriMesh {
        let positions = (0..8)
            .map(|i| Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32))
            .collect();
        let quads =
            [[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1], [4, 5, 7, 6]];
        let triangles = quads
            .iter()
            .enumerate()
            .filter(|(f, _)| !open.contains(f))
            .flat_map(|(_, q)| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        TriMesh::new(positions, triangles).expect("cube")
    }

    fn opts(res: u32) -> WatertightOptions {
        WatertightOptions { res, ..WatertightOptions::default() }
    }

    /// The conversion's offset surface of a unit cube at resolution `res` is a cube grown by
    /// `τ` (in the cube's units: `offset / (res · scale)`), rounded at its edges.
    #[test]
    fn a_closed_cube_grows_by_the_offset_and_stays_one_closed_piece() {
        let res = 32;
        let out = make_watertight(&cube_without(&[]), &opts(res), MemoryLimit::Unlimited)
            .expect("convert");
        let topo = out.mesh.topology();
        assert!(topo.is_watertight(), "{topo:?}");
        assert_eq!((topo.components, topo.euler, topo.misoriented_edges), (1, 2, 0));
        assert!(out.mesh.signed_volume() > 1.0, "outward and enclosing the cube");
        // Unit cube → 1 - 2 (0.75 + 2)/32 normalized units: τ in cube units.
        let tau = 0.75 / f64::from(res) / (1.0 - 2.0 * 2.75 / f64::from(res));
        let (lo, hi) = out.mesh.bounds();
        // Marching cubes on a linear field places face vertices within rounding of the offset.
        const FACE_TOL: f64 = 1e-4;
        for (a, b) in [(lo.x, 0.0), (lo.y, 0.0), (lo.z, 0.0), (hi.x, 1.0), (hi.y, 1.0), (hi.z, 1.0)]
        {
            assert!((f64::from(a - b).abs() - tau).abs() < FACE_TOL, "{a} vs {b} ± {tau}");
        }
        assert!(out.stats.enclosed_vertices > 0, "the cube's inside is enclosed");
    }

    #[test]
    fn an_open_box_becomes_a_closed_shell_around_its_walls() {
        let out = make_watertight(&cube_without(&[5]), &opts(32), MemoryLimit::Unlimited)
            .expect("convert");
        let topo = out.mesh.topology();
        assert!(topo.is_watertight(), "{topo:?}");
        // A cup: a genus-0 closed surface around the walls, the fill went in through the top.
        assert_eq!((topo.components, topo.euler), (1, 2));
        assert_eq!(out.stats.enclosed_vertices, 0);
        // Far less volume than the filled cube: only the walls, about 2τ thick.
        assert!(out.mesh.signed_volume() < 0.5, "volume {}", out.mesh.signed_volume());
    }

    #[test]
    fn a_single_triangle_becomes_a_slab_and_parts_can_be_kept_or_dropped() {
        let sheet = TriMesh::new(
            vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::new(3.0, 0.0, 0.0), Vec3::new(3.0, 0.1, 0.0)],
            vec![[0, 1, 2], [1, 3, 4]],
        )
        .expect("two triangles");
        let all = make_watertight(
            &sheet,
            &WatertightOptions { components: Components::All, ..opts(64) },
            MemoryLimit::Unlimited,
        )
        .expect("all");
        assert!(all.mesh.topology().is_watertight());
        assert_eq!(all.stats.components, 1, "the two triangles share a vertex");

        let apart = TriMesh::new(
            vec![
                Vec3::ZERO,
                Vec3::X,
                Vec3::Y,
                Vec3::new(3.0, 0.0, 0.0),
                Vec3::new(3.0, 0.1, 0.0),
                Vec3::new(3.0, 0.0, 0.1),
            ],
            vec![[0, 1, 2], [3, 4, 5]],
        )
        .expect("two parts");
        let all = make_watertight(
            &apart,
            &WatertightOptions { components: Components::All, ..opts(64) },
            MemoryLimit::Unlimited,
        )
        .expect("all");
        assert_eq!((all.mesh.topology().components, all.stats.dropped_components), (2, 0));
        let largest = make_watertight(
            &apart,
            &WatertightOptions { components: Components::Largest, ..opts(64) },
            MemoryLimit::Unlimited,
        )
        .expect("largest");
        assert_eq!(largest.mesh.topology().components, 1);
        assert_eq!(largest.stats.dropped_components, 1);
        assert!(largest.mesh.triangles.len() > largest.stats.dropped_triangles);
    }

    /// `parts` merged into one mesh, each moved by its offset.
    fn merged(parts: &[(TriMesh, Vec3)]) -> TriMesh {
        let mut out = TriMesh::default();
        for (part, at) in parts {
            let base = out.positions.len() as u32;
            out.positions.extend(part.positions.iter().map(|&p| p + *at));
            out.triangles.extend(part.triangles.iter().map(|t| t.map(|i| i + base)));
        }
        out
    }

    /// One voxel of a conversion at `res` of a mesh whose largest extent is `extent`, in the
    /// mesh's units: the grid spans the extent plus `offset + 2` voxels of margin on each side.
    fn voxel(extent: f64, res: u32, offset: f64) -> f64 {
        extent / (f64::from(res) - 2.0 * (offset + 2.0))
    }

    /// How far the conversion may lie from its input: the offset (0.75 voxels), plus marching
    /// cubes' facets and the rounding of the band's distances, which stay well under a voxel.
    const NEAR_INPUT_VOXELS: f64 = 2.5;

    #[test]
    fn every_outer_part_is_kept_by_default() {
        let open_box = cube_without(&[5]);
        let at = [Vec3::ZERO, Vec3::new(3.0, 0.0, 0.0), Vec3::new(0.0, 0.0, 3.0)];
        let input = merged(&at.map(|a| (open_box.clone(), a)));
        let res = 64;
        let out = make_watertight(&input, &opts(res), MemoryLimit::Unlimited).expect("convert");
        let topo = out.mesh.topology();
        assert!(topo.is_watertight(), "{topo:?}");
        assert_eq!((topo.components, out.stats.dropped_components), (3, 0));
        let h = voxel(4.0, res, 0.75);
        let tolerance = (NEAR_INPUT_VOXELS * h) as f32;
        let input_bvh = crate::geom::closest::MeshBvh::build(&input);
        for &p in &out.mesh.positions {
            let hit = input_bvh.closest(p, f32::INFINITY).expect("a closest point");
            assert!(
                hit.dist_sq.sqrt() <= tolerance,
                "{p} is {} from the boxes",
                hit.dist_sq.sqrt()
            );
        }
        // Each box has its own component, around it: every corner of the box within reach.
        for a in at {
            let box_near = |p: Vec3| {
                let lo = a - Vec3::splat(tolerance);
                let hi = a + Vec3::splat(1.0 + tolerance);
                p.cmpge(lo).all() && p.cmple(hi).all()
            };
            let around = out.mesh.positions.iter().filter(|&&p| box_near(p)).count();
            assert!(around > 0, "box at {a} has no surface");
            let (lo, hi) = (a, a + Vec3::ONE);
            for corner in [lo, hi, Vec3::new(lo.x, hi.y, lo.z), Vec3::new(hi.x, lo.y, hi.z)] {
                let d =
                    out.mesh.positions.iter().map(|p| p.distance(corner)).fold(f32::MAX, f32::min);
                assert!(
                    d <= tolerance,
                    "corner {corner} of the box at {a} is {d} from the surface"
                );
            }
        }
        let largest = WatertightOptions { components: Components::Largest, ..opts(res) };
        let one = make_watertight(&input, &largest, MemoryLimit::Unlimited).expect("largest");
        assert_eq!((one.mesh.topology().components, one.stats.dropped_components), (1, 2));
    }

    #[test]
    fn a_thin_open_sheet_becomes_a_closed_slab() {
        let sheet = TriMesh::new(
            vec![Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Y],
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .expect("sheet");
        let res = 64;
        let out = make_watertight(&sheet, &opts(res), MemoryLimit::Unlimited).expect("convert");
        let topo = out.mesh.topology();
        assert!(topo.is_watertight() && topo.misoriented_edges == 0, "{topo:?}");
        assert_eq!((topo.components, topo.euler), (1, 2), "one slab, genus 0");
        let (lo, hi) = out.mesh.bounds();
        let h = voxel(1.0, res, 0.75);
        // A slab 2τ thick around the sheet, τ = 0.75 voxels, up to the facets' rounding.
        let thickness = f64::from(hi.z - lo.z) / h;
        assert!((1.0..=2.0 * NEAR_INPUT_VOXELS).contains(&thickness), "{thickness} voxels thick");
        assert!(out.mesh.signed_volume() > 0.0);
    }

    #[test]
    fn inner_parts_go_and_the_outer_surface_stays() {
        let small = TriMesh {
            positions: cube_without(&[]).positions.iter().map(|&p| p * 0.2).collect(),
            triangles: cube_without(&[]).triangles,
        };
        let input = merged(&[(cube_without(&[]), Vec3::ZERO), (small, Vec3::splat(0.4))]);
        let res = 64;
        let alone = make_watertight(&cube_without(&[]), &opts(res), MemoryLimit::Unlimited)
            .expect("cube alone");
        let out = make_watertight(&input, &opts(res), MemoryLimit::Unlimited).expect("convert");
        assert_eq!(out.mesh.topology().components, 1, "the inner cube leaves no surface");
        assert_eq!(out.stats.dropped_components, 0);
        assert!(out.stats.enclosed_vertices > 0);
        assert_eq!(out.mesh, alone.mesh, "the outer surface is the cube's own conversion");
    }

    /// The triangle-driven band holds exactly the vertices a capped closest-point query finds,
    /// with the same distances, on a mesh of slivers, slanted faces and a degenerate triangle.
    #[test]
    fn the_band_matches_closest_point_queries() {
        let mut mesh = crate::geom::closest::test_meshes::icosphere(2, 0.3);
        let base = mesh.positions.len() as u32;
        mesh.positions.extend([
            Vec3::new(-0.4, -0.4, -0.4),
            Vec3::new(0.4, -0.38, 0.1),
            Vec3::new(0.4, -0.37, 0.1),
            Vec3::new(0.0, 0.42, -0.3),
        ]);
        mesh.triangles.extend([[base, base + 1, base + 2], [base, base + 1, base + 1]]);
        mesh.triangles.push([base + 3, base, base + 2]);
        let grid = Grid::new(32).expect("grid");
        let reach = 1.75 * grid.h();
        let band = Band::find(&mesh, grid, reach);
        let bvh = crate::geom::closest::MeshBvh::build(&mesh);
        let reach_sq = (reach * reach * (1.0 + 1e-3)) as f32;
        let mut expected = Vec::new();
        for x in 0..=32 {
            for y in 0..=32 {
                for z in 0..=32 {
                    let v = UVec3::new(x, y, z);
                    if let Some(hit) = bvh.closest(grid.vertex_pos(v).as_vec3(), reach_sq) {
                        expected.push((pack(v), hit.dist_sq.sqrt()));
                    }
                }
            }
        }
        let found: Vec<(u64, f32)> = band.keys.iter().copied().zip(band.dist.clone()).collect();
        assert!(!found.is_empty());
        assert_eq!(found, expected);
    }

    #[test]
    fn runs_flood_around_a_closed_ring_of_near_vertices() {
        // A closed box of near vertices on the 9³ vertex grid: 3..=5 on every axis, hollow.
        let res = 8;
        let mut near = Vec::new();
        for i in 3..=5u32 {
            for j in 3..=5u32 {
                for k in 3..=5u32 {
                    if [i, j, k] != [4, 4, 4] {
                        near.push(pack(UVec3::new(i, j, k)));
                    }
                }
            }
        }
        let runs = FarRuns::flood(&near, res);
        assert!(!runs.is_outside(UVec3::new(4, 4, 4)), "the centre is enclosed");
        for v in [[0, 0, 0], [4, 4, 0], [4, 4, 8], [2, 4, 4], [6, 4, 4], [4, 2, 4]] {
            assert!(runs.is_outside(UVec3::from(v)), "{v:?}");
        }
        // Opening one face lets the fill in.
        let open: Vec<u64> =
            near.iter().copied().filter(|&k| k != pack(UVec3::new(4, 4, 5))).collect();
        assert!(FarRuns::flood(&open, res).is_outside(UVec3::new(4, 4, 4)));
    }

    #[test]
    fn options_out_of_range_are_refused() {
        for bad in [
            WatertightOptions { res: 8, ..WatertightOptions::default() },
            WatertightOptions { res: MAX_RESOLUTION + 1, ..WatertightOptions::default() },
            WatertightOptions { offset: 0.5, ..WatertightOptions::default() },
            WatertightOptions { offset: 4.5, ..WatertightOptions::default() },
        ] {
            assert!(
                make_watertight(&cube_without(&[]), &bad, MemoryLimit::Unlimited).is_err(),
                "{bad:?}"
            );
        }
    }
}
