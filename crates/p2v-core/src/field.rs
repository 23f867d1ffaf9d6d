//! The vertex-consistent field (SPEC §3) and crack closing: plane values averaged per grid
//! vertex over the covered cells that touch it, then the set of meshed cells grown until the
//! surface can no longer leave it.
//!
//! **Averaging.** `D(v)` is the mean of `(v - p_i)·n_i` over the covered cells incident to `v`.
//! With [`Averaging::PreferUnmoved`] (default) a vertex that touches any cell whose pivot the
//! encoder did not move averages over those cells only: their planes are the true tangent
//! planes, a moved pivot's plane is not (see [`crate::pivot`]). A prototype measured this close
//! to exact signed distances on the same cells.
//!
//! **Cracks.** Wherever the averaged field changes sign across a face between a meshed and an
//! unmeshed cell, marching cubes would stop at that face and leave a hole. Each round adds every
//! unmeshed cell across such a face; a corner of an added cell that no covered cell touches gets
//! the mean plane value of the covered cells in the nearest ring around it (ring 1, 2, … up to
//! [`FieldOptions::max_ring`]), a function of the vertex alone, so every cell reads the same
//! value there. When a round adds nothing, no sign change faces an unmeshed cell and the marching
//! cubes surface is closed. Growth is bounded (rounds and added cells): planes extrapolated past
//! a sharp edge or a sign-inconsistent region can otherwise grow sheets without end; hitting a
//! bound is reported in [`FieldStats::cracks_left`].
//!
//! Cost: `O(C log C)` for `C` cells (one sort of the corner keys), lookups through
//! [`CellIndex`] rows; parallel and deterministic.

use glam::{IVec3, UVec3};
use rayon::prelude::*;
use rustc_hash::{FxHashMap, FxHashSet};
use serde::{Deserialize, Serialize};

use crate::active::CellIndex;
use crate::grid::{Grid, pack, unpack};
use crate::lift::LiftedCells;
use crate::mc::tables::CORNER_OFFSETS;

/// Field values closer to zero than this fraction of `h` become exactly zero (outside).
///
/// A surface that passes through grid vertices (a CAD face on a grid plane: with the default
/// margin the extreme faces of the longest axis always lie on one) gives those vertices values
/// that are zero up to `f32` rounding of pivots and distances, about `1e-5`–`1e-4 h`. Their
/// signs are noise, and marching cubes turns sign noise into specks and tunnels; made exactly
/// zero they all count as outside and the surface stays one sheet. The shift is below `1e-4 h`.
pub const ZERO_SNAP: f32 = 1e-4;

/// `value` with magnitudes below [`ZERO_SNAP`]` · h` set to zero.
#[inline]
pub fn snap_zero(value: f32, h: f32) -> f32 {
    if value.abs() < ZERO_SNAP * h { 0.0 } else { value }
}

/// How plane values are averaged at a vertex.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Averaging {
    /// The paper: the mean over every covered cell touching the vertex.
    Plain,
    /// The mean over cells with unmoved pivots where any touch the vertex, else over all.
    #[default]
    PreferUnmoved,
}

/// How the decoder closes cracks at the border of the covered cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum CrackRule {
    /// Leave them: the paper's literal decoder.
    Off,
    /// Grow the meshed cells across sign-changing faces, extrapolating planes ([`close_cracks`]).
    Grow,
    /// Make the border vertices agree with the side of the uncovered cells they touch
    /// ([`fix_crack_signs`]), so the surface stays in the covered cells; where that cannot be
    /// made consistent, grow ([`close_cracks`]) for what is left.
    #[default]
    FixSigns,
}

/// Options of the field and crack-closing step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FieldOptions {
    /// Averaging rule.
    pub averaging: Averaging,
    /// How cracks are closed (the paper's literal decoder does not close them).
    pub cracks: CrackRule,
    /// Most growth rounds.
    pub max_rounds: u32,
    /// Most added cells, as a fraction of the covered cells.
    pub max_grown_fraction: f64,
    /// Farthest ring searched for planes to extrapolate to a new vertex.
    pub max_ring: u32,
}

impl Default for FieldOptions {
    fn default() -> Self {
        FieldOptions {
            averaging: Averaging::PreferUnmoved,
            cracks: CrackRule::default(),
            max_rounds: 16,
            max_grown_fraction: 0.25,
            max_ring: 4,
        }
    }
}

/// What the field step did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct FieldStats {
    /// Cells covered by tokens.
    pub covered_cells: usize,
    /// Cells added by crack closing.
    pub grown_cells: usize,
    /// Growth rounds that added cells.
    pub rounds: u32,
    /// Whether crack closing stopped at a bound with cracks left open. Best: false.
    pub cracks_left: bool,
    /// Border vertices whose sign [`fix_crack_signs`] set.
    pub fixed_vertices: usize,
    /// Cells that crack closing wanted but could not value (no plane within `max_ring`).
    pub unvalued_cells: usize,
}

/// A scalar field on the vertices of a sparse set of cells: the input of sparse marching cubes.
#[derive(Debug, Clone)]
pub struct Field {
    /// The grid.
    pub grid: Grid,
    /// Packed keys of the cells to mesh, ascending.
    pub cells: Vec<u64>,
    /// Per cell, whether it carries data (a token, or an active voxel) rather than having been
    /// added by crack closing.
    pub covered: Vec<bool>,
    /// Per cell, the indices into `vertices` of its 8 corners ([`CORNER_OFFSETS`] order).
    pub cell_vertices: Vec<[u32; 8]>,
    /// Packed keys of the grid vertices of those cells, ascending.
    pub vertices: Vec<u64>,
    /// Field value per vertex: signed distance, normalized units, negative inside.
    pub values: Vec<f32>,
    /// How the field was made.
    pub stats: FieldStats,
    vertex_index: CellIndex,
}

impl Field {
    /// The position of grid vertex `v` in `vertices`.
    #[inline]
    pub fn vertex(&self, v: UVec3) -> Option<usize> {
        self.vertex_index.find(&self.vertices, v)
    }

    /// A field on `cells` (sorted, unique keys, all covered) with the value of each vertex from
    /// `value`, snapped by [`snap_zero`].
    pub fn from_fn(grid: Grid, cells: Vec<u64>, value: impl Fn(UVec3) -> f32 + Sync) -> Field {
        let (vertices, vertex_index, cell_vertices) = corner_table(grid, &cells, |_, _, _| {});
        let h = grid.h() as f32;
        let values = vertices.par_iter().map(|&v| snap_zero(value(unpack(v)), h)).collect();
        let covered = vec![true; cells.len()];
        let stats = FieldStats { covered_cells: cells.len(), ..FieldStats::default() };
        Field { grid, cells, covered, cell_vertices, vertices, values, stats, vertex_index }
    }
}

/// The sorted unique corner vertices of `cells` (sorted, unique), their index, and each cell's 8
/// corner indices, by an 8-way merge: for each corner offset `δ` the keys `cell + pack(δ)` are
/// sorted because `cells` is, so no sort is needed. `visit(vertex, cell, corner)` sees every
/// cell corner once, in vertex order, and for one vertex in corner order (deterministic sums).
fn corner_table(
    grid: Grid,
    cells: &[u64],
    mut visit: impl FnMut(u32, usize, usize),
) -> (Vec<u64>, CellIndex, Vec<[u32; 8]>) {
    let offsets: [u64; 8] = CORNER_OFFSETS.map(|o| pack(UVec3::from(o.map(u32::from))));
    let n = cells.len();
    let mut heads = [0usize; 8];
    let mut vertices = Vec::with_capacity(n + n / 2);
    let mut cell_vertices = vec![[0u32; 8]; n];
    loop {
        let mut min = u64::MAX;
        for d in 0..8 {
            if heads[d] < n {
                min = min.min(cells[heads[d]] + offsets[d]);
            }
        }
        if min == u64::MAX {
            break;
        }
        let vi = vertices.len() as u32;
        vertices.push(min);
        for d in 0..8 {
            let h = heads[d];
            if h < n && cells[h] + offsets[d] == min {
                cell_vertices[h][d] = vi;
                visit(vi, h, d);
                heads[d] += 1;
            }
        }
    }
    let vertex_index = CellIndex::new(grid.res() + 1, &vertices);
    (vertices, vertex_index, cell_vertices)
}

/// Running sums for [`Averaging`].
#[derive(Default, Clone, Copy)]
struct Mean {
    all: f64,
    all_n: u32,
    unmoved: f64,
    unmoved_n: u32,
}

impl Mean {
    fn add(&mut self, value: f32, moved: bool) {
        self.all += f64::from(value);
        self.all_n += 1;
        if !moved {
            self.unmoved += f64::from(value);
            self.unmoved_n += 1;
        }
    }

    fn get(&self, averaging: Averaging) -> Option<f32> {
        match averaging {
            Averaging::PreferUnmoved if self.unmoved_n > 0 => {
                Some((self.unmoved / f64::from(self.unmoved_n)) as f32)
            }
            _ if self.all_n > 0 => Some((self.all / f64::from(self.all_n)) as f32),
            _ => None,
        }
    }
}

/// Corner indices of the 6 faces of a cell, with the neighbour offset across each.
const FACES: [([usize; 4], [i32; 3]); 6] = [
    ([0, 2, 4, 6], [-1, 0, 0]),
    ([1, 3, 5, 7], [1, 0, 0]),
    ([0, 1, 4, 5], [0, -1, 0]),
    ([2, 3, 6, 7], [0, 1, 0]),
    ([0, 1, 2, 3], [0, 0, -1]),
    ([4, 5, 6, 7], [0, 0, 1]),
];

/// The vertex-consistent field of the lifted cells on `grid`, with cracks closed.
pub fn vertex_field(lifted: &LiftedCells, grid: Grid, opts: &FieldOptions) -> Field {
    let h = grid.h() as f32;
    let cell_index = CellIndex::new(grid.res(), &lifted.keys);
    let mut values: Vec<f32> = Vec::with_capacity(lifted.len() + lifted.len() / 2);
    let mut mean = Mean::default();
    let finish = |mean: &Mean| snap_zero(mean.get(opts.averaging).unwrap_or(0.0), h);
    let (vertices, vertex_index, cell_vertices) =
        corner_table(grid, &lifted.keys, |v, cell, corner| {
            if v as usize > values.len() {
                values.push(finish(&mean));
                mean = Mean::default();
            }
            mean.add(corner_value(lifted, cell, corner, h), lifted.moved[cell]);
        });
    if !vertices.is_empty() {
        values.push(finish(&mean));
    }
    let mut field = Field {
        grid,
        cells: lifted.keys.clone(),
        covered: vec![true; lifted.len()],
        cell_vertices,
        vertices,
        values,
        stats: FieldStats { covered_cells: lifted.len(), ..FieldStats::default() },
        vertex_index,
    };
    match opts.cracks {
        CrackRule::Off => {}
        CrackRule::Grow => {
            close_cracks(&mut field, opts, None, |v| ring_value(lifted, &cell_index, grid, v, opts))
        }
        CrackRule::FixSigns => {
            let touched = fix_crack_signs(&mut field);
            close_cracks(&mut field, opts, Some(&touched), |v| {
                ring_value(lifted, &cell_index, grid, v, opts)
            });
        }
    }
    field
}

#[inline]
fn corner_value(lifted: &LiftedCells, cell: usize, corner: usize, h: f32) -> f32 {
    let o = CORNER_OFFSETS[corner];
    let off = glam::Vec3::new(f32::from(o[0]), f32::from(o[1]), f32::from(o[2])) - 0.5;
    lifted.center_values[cell] + h * off.dot(lifted.normals[cell])
}

/// Magnitude given to a border vertex whose sign [`fix_crack_signs`] sets, as a fraction of `h`:
/// the vertex's planes disagreed with the side it must be on, so the surface is pulled onto it
/// (within the [`ZERO_SNAP`] noise level) rather than guessed farther away.
const FIXED_MAGNITUDE: f32 = ZERO_SNAP;

/// Closes most cracks without leaving the covered cells. The surface lies inside the active
/// voxels, so an uncovered cell is wholly inside or wholly outside, and so is every grid vertex
/// it touches. A crack is a face between a covered cell and an uncovered cell `U` whose corners
/// disagree in sign; such cells `U` are grouped when they share a valued corner (they then lie
/// on the same side), each group takes the sign its valued corners vote for (weighted by value,
/// clamped to `±h`), and every valued corner of the group that disagrees gets that sign with
/// magnitude [`FIXED_MAGNITUDE`]` · h`. One pass, from the averaged values only: repeating it
/// would let one wrong vote cascade along a thin part (measured on ADIS16480 at 256), so what
/// the pass creates or leaves is closed by [`close_cracks`].
///
/// Returns the covered cells that touch a changed vertex: the only places a crack can be left.
pub fn fix_crack_signs(field: &mut Field) -> Vec<usize> {
    let grid = field.grid;
    let res = grid.res() as i32;
    let h = grid.h() as f32;
    let cell_index = CellIndex::new(grid.res(), &field.cells);
    let cells = &field.cells;
    let mut cracked: Vec<u64> = (0..cells.len())
        .into_par_iter()
        .flat_map_iter(|c| {
            let vals = field.cell_vertices[c].map(|v| field.values[v as usize]);
            let idx = unpack(cells[c]).as_ivec3();
            let cell_index = &cell_index;
            FACES.iter().filter_map(move |(corners, off)| {
                let neg = corners.iter().filter(|&&k| vals[k] < 0.0).count();
                if neg == 0 || neg == 4 {
                    return None;
                }
                let n = idx + IVec3::from(*off);
                if n.min_element() < 0 || n.max_element() >= res {
                    return None;
                }
                // ±z neighbours sit next to the cell in key order: no lookup needed.
                let covered = match off[2] {
                    1 => cells.get(c + 1) == Some(&(cells[c] + 1)),
                    -1 => c > 0 && cells[c - 1] + 1 == cells[c],
                    _ => cell_index.find(cells, n.as_uvec3()).is_some(),
                };
                (!covered).then(|| pack(n.as_uvec3()))
            })
        })
        .collect();
    cracked.sort_unstable();
    cracked.dedup();
    if cracked.is_empty() {
        return Vec::new();
    }
    // Valued corners of each cracked cell, and groups of cells sharing one.
    let corners: Vec<Vec<u32>> = cracked
        .iter()
        .map(|&k| {
            let idx = unpack(k);
            CORNER_OFFSETS
                .iter()
                .filter_map(|o| field.vertex(idx + UVec3::from(o.map(u32::from))).map(|v| v as u32))
                .collect()
        })
        .collect();
    let mut group: Vec<usize> = (0..cracked.len()).collect();
    fn root(g: &mut [usize], mut x: usize) -> usize {
        while g[x] != x {
            g[x] = g[g[x]];
            x = g[x];
        }
        x
    }
    let mut owner: FxHashMap<u32, usize> = FxHashMap::default();
    for (c, vs) in corners.iter().enumerate() {
        for &v in vs {
            let first = *owner.entry(v).or_insert(c);
            let (a, b) = (root(&mut group, first), root(&mut group, c));
            if a != b {
                group[a.max(b)] = a.min(b);
            }
        }
    }
    let mut votes = vec![0.0f64; cracked.len()];
    for (c, vs) in corners.iter().enumerate() {
        let g = root(&mut group, c);
        votes[g] +=
            vs.iter().map(|&v| f64::from(field.values[v as usize].clamp(-h, h))).sum::<f64>();
    }
    let mut fixed = vec![false; field.vertices.len()];
    for (c, vs) in corners.iter().enumerate() {
        let inside = votes[root(&mut group, c)] < 0.0;
        for &v in vs {
            let v = v as usize;
            if !fixed[v] && (field.values[v] < 0.0) != inside {
                field.values[v] = if inside { -FIXED_MAGNITUDE * h } else { FIXED_MAGNITUDE * h };
                fixed[v] = true;
                field.stats.fixed_vertices += 1;
            }
        }
    }
    let mut touched: Vec<usize> = (0..field.vertices.len())
        .filter(|&v| fixed[v])
        .flat_map(|v| {
            let idx = unpack(field.vertices[v]);
            CORNER_OFFSETS
                .iter()
                .filter_map(move |o| {
                    let o = UVec3::from(o.map(u32::from));
                    if idx.cmplt(o).any() { None } else { Some(idx - o) }
                })
                .filter_map(|c| cell_index.find(&field.cells, c))
                .collect::<Vec<_>>()
        })
        .collect();
    touched.sort_unstable();
    touched.dedup();
    touched
}

/// Grows `field` across every sign-changing face that looks at an unmeshed cell (module docs).
///
/// `new_value` gives the value of a grid vertex that no meshed cell touches yet (`None`: no
/// value can be had there, and the cell that needs it is not added).
///
/// Only faces of the cells in `from` (indices into `field.cells`; `None`: all) are checked in
/// the first round.
pub fn close_cracks(
    field: &mut Field,
    opts: &FieldOptions,
    from: Option<&[usize]>,
    new_value: impl Fn(UVec3) -> Option<f32> + Sync,
) {
    let grid = field.grid;
    let res = grid.res() as i32;
    let covered_count = field.cells.len();
    let cap = ((covered_count as f64 * opts.max_grown_fraction) as usize).max(1024);
    let cell_index = CellIndex::new(grid.res(), &field.cells);
    let mut grown: FxHashSet<u64> = FxHashSet::default();
    let mut new_values: FxHashMap<u64, f32> = FxHashMap::default();
    let corners_of =
        |c: usize| (field.cells[c], field.cell_vertices[c].map(|v| field.values[v as usize]));
    let mut frontier: Vec<(u64, [f32; 8])> = match from {
        Some(cells) => cells.iter().map(|&c| corners_of(c)).collect(),
        None => (0..field.cells.len()).into_par_iter().map(corners_of).collect(),
    };
    let mut unvalued: FxHashSet<u64> = FxHashSet::default();

    loop {
        let mut candidates: Vec<u64> = frontier
            .par_iter()
            .flat_map_iter(|(key, vals)| {
                let idx = unpack(*key).as_ivec3();
                FACES.iter().filter_map(move |(corners, off)| {
                    let neg = corners.iter().filter(|&&c| vals[c] < 0.0).count();
                    if neg == 0 || neg == 4 {
                        return None;
                    }
                    let n = idx + IVec3::from(*off);
                    if n.min_element() < 0 || n.max_element() >= res {
                        return None;
                    }
                    Some(n.as_uvec3())
                })
            })
            .filter(|&n| cell_index.find(&field.cells, n).is_none())
            .map(pack)
            .collect();
        candidates.sort_unstable();
        candidates.dedup();
        candidates.retain(|k| !grown.contains(k) && !unvalued.contains(k));
        if candidates.is_empty() {
            break;
        }
        if field.stats.rounds >= opts.max_rounds || grown.len() + candidates.len() > cap {
            field.stats.cracks_left = true;
            break;
        }
        // Values of the new corners first (in parallel), then the cells that can be valued.
        let mut missing: Vec<u64> = candidates
            .iter()
            .flat_map(|&k| {
                let idx = unpack(k);
                CORNER_OFFSETS.map(|o| pack(idx + UVec3::from(o.map(u32::from))))
            })
            .filter(|v| field.vertex(unpack(*v)).is_none() && !new_values.contains_key(v))
            .collect();
        missing.sort_unstable();
        missing.dedup();
        let extrapolated: Vec<(u64, Option<f32>)> = missing
            .par_iter()
            .map(|&v| (v, new_value(unpack(v)).map(|x| snap_zero(x, grid.h() as f32))))
            .collect();
        let mut no_value: FxHashSet<u64> = FxHashSet::default();
        for (v, value) in extrapolated {
            match value {
                Some(x) => {
                    new_values.insert(v, x);
                }
                None => {
                    no_value.insert(v);
                }
            }
        }
        let mut next = Vec::with_capacity(candidates.len());
        for k in candidates {
            let idx = unpack(k);
            let corners = CORNER_OFFSETS.map(|o| pack(idx + UVec3::from(o.map(u32::from))));
            if corners.iter().any(|v| no_value.contains(v)) {
                unvalued.insert(k);
                continue;
            }
            let vals = corners.map(|v| match field.vertex(unpack(v)) {
                Some(i) => field.values[i],
                None => new_values.get(&v).copied().unwrap_or(0.0),
            });
            grown.insert(k);
            next.push((k, vals));
        }
        field.stats.rounds += 1;
        frontier = next;
    }
    field.stats.grown_cells = grown.len();
    field.stats.unvalued_cells = unvalued.len();
    if grown.is_empty() {
        return;
    }

    let mut cells = field.cells.clone();
    cells.extend(grown.iter().copied());
    cells.par_sort_unstable();
    let covered =
        cells.par_iter().map(|&c| cell_index.find(&field.cells, unpack(c)).is_some()).collect();
    let (vertices, vertex_index, cell_vertices) = corner_table(grid, &cells, |_, _, _| {});
    let values = vertices
        .par_iter()
        .map(|&v| match field.vertex(unpack(v)) {
            Some(i) => field.values[i],
            None => new_values.get(&v).copied().unwrap_or(0.0),
        })
        .collect();
    *field = Field {
        grid,
        cells,
        covered,
        cell_vertices,
        vertices,
        values,
        stats: field.stats,
        vertex_index,
    };
}

/// The mean plane value at vertex `v` of the covered cells in the nearest non-empty ring
/// around it; ring `k` is the shell of cells at Chebyshev distance `k` from the 8 cells that
/// touch `v`.
fn ring_value(
    lifted: &LiftedCells,
    cell_index: &CellIndex,
    grid: Grid,
    v: UVec3,
    opts: &FieldOptions,
) -> Option<f32> {
    let v = v.as_ivec3();
    let res = grid.res() as i32;
    for k in 1..=opts.max_ring as i32 {
        let mut mean = Mean::default();
        for i in (v.x - 1 - k)..=(v.x + k) {
            for j in (v.y - 1 - k)..=(v.y + k) {
                for l in (v.z - 1 - k)..=(v.z + k) {
                    let c = IVec3::new(i, j, l);
                    let ring = ((v - 1 - c).max(c - v)).max(IVec3::ZERO).max_element();
                    if ring != k || c.min_element() < 0 || c.max_element() >= res {
                        continue;
                    }
                    if let Some(ci) = cell_index.find(&lifted.keys, c.as_uvec3()) {
                        mean.add(lifted.value_at(ci, &grid, v.as_uvec3()), lifted.moved[ci]);
                    }
                }
            }
        }
        if let Some(x) = mean.get(opts.averaging) {
            return Some(x);
        }
    }
    None
}
