//! Lifting (SPEC §3, §4): tokens → the cells of the decode grid, each with the plane of the
//! token that covers it.
//!
//! A token `(p, s)` of level `r` lies in voxel `C = floor((p + 0.5) r)` with centre `c`; it
//! stands for the plane with unit normal `n = s (c - p)/|c - p|` through `p`, whose signed
//! distance at any point `x` is `(x - c)·n + s |c - p|`. On a decode grid of resolution
//! `R = m r` the voxel splits into `m³` cells that all carry this plane (`m = 1` for tokens
//! decoded at their own level). A plane is stored by its value at the cell centre and its
//! normal, so corner values are sums of small numbers and stay accurate in `f32`.
//!
//! Also recognized here: pivots the encoder's feasibility step moved — a coordinate on the wall
//! of the voxel shrunk by `wall_eps · h`, or a distance of `center_eps · h` from the centre (see
//! [`crate::encode::pivot`]); the field step trusts them less.
//!
//! Two steps, each the CPU twin of a GPU stage of `p2v-gpu`: [`lift_tokens`] (per token: its
//! voxel, plane and moved flag; `shaders/lift_tokens.wgsl`) and [`lift_cells`] (the decode
//! cells of those planes, sorted; `shaders/lift_cells.wgsl`). [`lift`] runs both.
//!
//! Cost `O(N m³)` for `N` tokens, plus a sort of each slab of cells (one `x` of the grid). The
//! CPU decoder lifts every cell only for tokens at the decode resolution; for coarser ones
//! [`crate::decode::crossing`] makes just the cells the surface crosses, with the same field there.

use glam::{DVec3, UVec3, Vec3};
use rayon::prelude::*;

use crate::decode::cube::CORNER_OFFSETS;
use crate::error::{Error, Result};
use crate::format::PivotRecord;
use crate::format::TokenSet;
use crate::geom::grid::{Grid, pack};

/// The cells of a decode grid that tokens cover, sorted by key, with one plane each.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LiftedCells {
    /// Packed cell keys on the decode grid, strictly ascending.
    pub keys: Vec<u64>,
    /// Unit plane normal per cell (outward: towards positive values).
    pub normals: Vec<Vec3>,
    /// Signed plane distance at the cell centre, normalized units.
    pub center_values: Vec<f32>,
    /// Whether the cell's token had been moved into its voxel by the encoder.
    pub moved: Vec<bool>,
    /// Tokens dropped because their pivot sat on their voxel centre (no normal).
    pub degenerate_tokens: usize,
}

impl LiftedCells {
    /// Number of cells.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether no cell is covered.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The plane of cell `i`.
    #[inline]
    pub fn plane(&self, i: usize) -> CellPlane {
        CellPlane {
            normal: self.normals[i],
            center_value: self.center_values[i],
            moved: self.moved[i],
        }
    }

    /// The plane values at the 8 corners of cell `i` (corner order of [`CORNER_OFFSETS`]), on a
    /// grid of cell size `h`.
    #[inline]
    pub fn corner_values(&self, i: usize, h: f32) -> [f32; 8] {
        let plane = self.plane(i);
        std::array::from_fn(|c| plane.corner_value(c, h))
    }

    /// The plane value of cell `i` at grid vertex `v`, anywhere in space (used to extrapolate
    /// planes to vertices that no covered cell touches).
    #[inline]
    pub fn value_at(&self, i: usize, grid: &Grid, v: UVec3) -> f32 {
        self.plane(i).value_at(grid, crate::geom::grid::unpack(self.keys[i]), v)
    }
}

/// The plane one decode cell carries: its unit normal, its value at the cell centre and whether
/// its token's pivot had been moved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellPlane {
    /// Unit plane normal (outward: towards positive values).
    pub normal: Vec3,
    /// Signed plane distance at the cell centre, normalized units.
    pub center_value: f32,
    /// Whether the cell's token had been moved into its voxel by the encoder.
    pub moved: bool,
}

impl CellPlane {
    /// The plane value at corner `corner` ([`CORNER_OFFSETS`] order) of its cell, on a grid of
    /// cell size `h`: a sum of small numbers, accurate in `f32`.
    #[inline]
    pub fn corner_value(&self, corner: usize, h: f32) -> f32 {
        self.center_value + corner_offset(self.normal, corner, h)
    }

    /// The plane value at grid vertex `v`, anywhere in space, for the plane of cell `cell`.
    #[inline]
    pub fn value_at(&self, grid: &Grid, cell: UVec3, v: UVec3) -> f32 {
        let c = grid.cell_center(cell);
        let x = grid.vertex_pos(v);
        ((x - c).dot(self.normal.as_dvec3()) + f64::from(self.center_value)) as f32
    }
}

/// What a plane of unit normal `normal` adds to its value at a cell's centre at the cell's
/// corner `corner` ([`CORNER_OFFSETS`] order), on a grid of cell size `h`: `h (o - ½)·n`.
#[inline]
pub fn corner_offset(normal: Vec3, corner: usize, h: f32) -> f32 {
    let o = CORNER_OFFSETS[corner];
    let off = Vec3::new(f32::from(o[0]), f32::from(o[1]), f32::from(o[2])) - 0.5;
    h * off.dot(normal)
}

/// The plane of one token, on its own level's grid: what [`lift_tokens`] computes per token.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TokenPlane {
    /// The token's voxel on its own level's grid.
    pub cell: UVec3,
    /// Decode cells per voxel edge: the decode resolution over the token's level.
    pub factor: u32,
    /// Unit plane normal (outward: towards positive values).
    pub normal: Vec3,
    /// Signed plane distance at the voxel centre, normalized units.
    pub center_value: f32,
    /// Whether the encoder's feasibility step had moved the pivot (module docs).
    pub moved: bool,
}

/// Fails unless the resolution of `grid` is a multiple of every token level of `tokens`.
pub fn check_levels(tokens: &TokenSet, grid: Grid) -> Result<()> {
    match tokens.meta.levels.iter().find(|&&r| !grid.res().is_multiple_of(r)) {
        Some(&r) => Err(Error::options(format!(
            "decode resolution {} is not a multiple of token level {r}",
            grid.res()
        ))),
        None => Ok(()),
    }
}

/// The plane of token `t` of `tokens` for the decode grid `grid` (whose resolution
/// [`check_levels`] accepted), or `None` when its pivot sits on its voxel centre (no normal).
/// CPU twin of `shaders/lift_tokens.wgsl`.
pub fn lift_token(tokens: &TokenSet, t: usize, grid: Grid) -> Option<TokenPlane> {
    let r = tokens.meta.levels[usize::from(tokens.levels[t])];
    let level = Grid::new(r).ok()?;
    let p = tokens.pivots[t];
    let idx = level.cell_of(p);
    let c = level.cell_center(idx);
    let pd = p.as_dvec3();
    let dist = (c - pd).length();
    if dist < 1e-9 * level.h() {
        return None;
    }
    let s = f64::from(tokens.signs[t]);
    let n = s * (c - pd) / dist;
    let moved = is_moved(pd, level.vertex_pos(idx), dist, level.h(), &tokens.meta.pivot);
    Some(TokenPlane {
        cell: idx,
        factor: grid.res() / r,
        normal: n.as_vec3(),
        center_value: (s * dist) as f32,
        moved,
    })
}

/// Whether pivot `p`, at distance `dist` from the centre of its voxel (lower corner `lo`, edge
/// `h`), is one the encoder's feasibility step moved (module docs): on a wall of the voxel
/// shrunk by `wall_eps · h`, or pushed off the centre by exactly `center_eps · h`, both within
/// `f32` rounding.
pub fn is_moved(p: DVec3, lo: DVec3, dist: f64, h: f64, opts: &PivotRecord) -> bool {
    let tol = 0.25 * opts.wall_eps * h;
    let on_wall = |a: usize| {
        (p[a] - (lo[a] + opts.wall_eps * h)).abs() <= tol
            || (p[a] - (lo[a] + (1.0 - opts.wall_eps) * h)).abs() <= tol
    };
    let off_center = (dist - opts.center_eps * h).abs() <= 0.05 * opts.center_eps * h;
    (0..3).any(on_wall) || off_center
}

/// The plane of every token of `tokens` on the decode grid `grid` ([`lift_token`]), in token
/// order. Fails unless the grid's resolution is a multiple of every token level.
pub fn lift_tokens(tokens: &TokenSet, grid: Grid) -> Result<Vec<Option<TokenPlane>>> {
    check_levels(tokens, grid)?;
    Ok((0..tokens.len()).into_par_iter().map(|t| lift_token(tokens, t, grid)).collect())
}

/// The plane value at the centre of decode cell `fine` (grid `grid`) of the token plane
/// `plane`: its own centre value when the token's voxel is one decode cell.
#[inline]
pub fn fine_cell_value(plane: &TokenPlane, fine: UVec3, grid: Grid) -> f32 {
    let fine_h = grid.h();
    let coarse_c = (plane.cell.as_dvec3() + 0.5) * (fine_h * f64::from(plane.factor)) - 0.5;
    let fine_c = (fine.as_dvec3() + 0.5) * fine_h - 0.5;
    ((fine_c - coarse_c).dot(plane.normal.as_dvec3()) + f64::from(plane.center_value)) as f32
}

/// Lifts every token of `tokens` onto the decode grid `grid`, whose resolution must be a
/// multiple of every token level. Fails when two tokens cover the same cell.
pub fn lift(tokens: &TokenSet, grid: Grid) -> Result<LiftedCells> {
    lift_cells(&lift_tokens(tokens, grid)?, grid)
}

/// The decode cells that the token planes `planes` ([`lift_tokens`]) cover, sorted by key.
/// Fails when two tokens cover the same cell. CPU twin of `shaders/lift_cells.wgsl`.
///
/// Cells are made one slab of the decode grid at a time (one `x`; keys are `x`-major), from the
/// tokens of each factor whose voxel spans that slab, which the planes sorted by factor and key
/// give as one range per factor; each slab is sorted on its own, so no sort of all cells.
pub fn lift_cells(planes: &[Option<TokenPlane>], grid: Grid) -> Result<LiftedCells> {
    let degenerate_tokens = planes.iter().filter(|t| t.is_none()).count();
    let mut sorted: Vec<&TokenPlane> = planes.iter().flatten().collect();
    sorted.par_sort_unstable_by_key(|t| (t.factor, pack(t.cell)));
    // Index ranges of `sorted` with one factor each.
    let mut groups: Vec<std::ops::Range<usize>> = Vec::new();
    let mut start = 0;
    while start < sorted.len() {
        let m = sorted[start].factor;
        let end = start + sorted[start..].partition_point(|t| t.factor == m);
        groups.push(start..end);
        start = end;
    }
    let slabs: Vec<Vec<(u64, f32, u32)>> = (0..grid.res())
        .into_par_iter()
        .map(|x| {
            // Each group's tokens of this slab, as a range of `sorted`; each gives `m²` cells.
            let in_slab: Vec<(std::ops::Range<usize>, u32)> = groups
                .iter()
                .map(|group| {
                    let tokens = &sorted[group.clone()];
                    let m = tokens[0].factor;
                    let first = tokens.partition_point(|t| t.cell.x < x / m);
                    let count = tokens[first..].partition_point(|t| t.cell.x == x / m);
                    (first..first + count, m)
                })
                .collect();
            let cells = in_slab.iter().map(|(r, m)| r.len() * (m * m) as usize).sum();
            let mut slab = Vec::with_capacity(cells);
            for (group, (range, m)) in groups.iter().zip(in_slab) {
                let tokens = &sorted[group.clone()];
                let (first, count) = (range.start, range.len());
                // Rows of tokens with one voxel y, each row's cells in (y, z) order: the
                // group's cells of the slab come out sorted.
                let mut row = first;
                while row < first + count {
                    let y = tokens[row].cell.y;
                    let end = row + tokens[row..first + count].partition_point(|t| t.cell.y == y);
                    for j in 0..m {
                        for (i, t) in tokens[row..end].iter().enumerate() {
                            let plane = (group.start + row + i) as u32;
                            for k in 0..m {
                                let fine = UVec3::new(x, t.cell.y * m + j, t.cell.z * m + k);
                                slab.push((pack(fine), fine_cell_value(t, fine, grid), plane));
                            }
                        }
                    }
                    row = end;
                }
            }
            // A stable sort merges the groups' sorted runs in linear passes.
            slab.sort_by_key(|c| c.0);
            slab
        })
        .collect();
    let duplicate = slabs
        .par_iter()
        .find_map_any(|slab| slab.windows(2).find(|w| w[0].0 == w[1].0).map(|w| w[0].0));
    if let Some(key) = duplicate {
        return Err(Error::token(format!(
            "two tokens cover the same decode cell {}",
            crate::geom::grid::unpack(key)
        )));
    }
    let total = slabs.iter().map(Vec::len).sum();
    let mut lifted = LiftedCells {
        keys: vec![0; total],
        normals: vec![Vec3::ZERO; total],
        center_values: vec![0.0; total],
        moved: vec![false; total],
        degenerate_tokens,
    };
    let lens: Vec<usize> = slabs.iter().map(Vec::len).collect();
    split_by(&mut lifted.keys, &lens)
        .into_par_iter()
        .zip(split_by(&mut lifted.normals, &lens))
        .zip(split_by(&mut lifted.center_values, &lens))
        .zip(split_by(&mut lifted.moved, &lens))
        .zip(&slabs)
        .for_each(|((((keys, normals), values), moved), slab)| {
            for (i, &(key, value, plane)) in slab.iter().enumerate() {
                keys[i] = key;
                normals[i] = sorted[plane as usize].normal;
                values[i] = value;
                moved[i] = sorted[plane as usize].moved;
            }
        });
    Ok(lifted)
}

/// `data` cut into consecutive slices of the lengths `lens` (which sum to its length).
fn split_by<'a, T>(mut data: &'a mut [T], lens: &[usize]) -> Vec<&'a mut [T]> {
    lens.iter()
        .map(|&n| {
            let (head, tail) = std::mem::take(&mut data).split_at_mut(n);
            data = tail;
            head
        })
        .collect()
}
