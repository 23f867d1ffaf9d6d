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
//! [`crate::pivot`]); the field step trusts them less.
//!
//! Cost `O(N m³)` for `N` tokens, plus a sort of the cells.

use glam::{UVec3, Vec3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::grid::{Grid, pack};
use crate::mc::tables::CORNER_OFFSETS;
use crate::token::TokenSet;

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

    /// The plane values at the 8 corners of cell `i` (corner order of [`CORNER_OFFSETS`]), on a
    /// grid of cell size `h`.
    #[inline]
    pub fn corner_values(&self, i: usize, h: f32) -> [f32; 8] {
        let (n, d) = (self.normals[i], self.center_values[i]);
        CORNER_OFFSETS.map(|o| {
            d + h * (Vec3::new(f32::from(o[0]), f32::from(o[1]), f32::from(o[2])) - 0.5).dot(n)
        })
    }

    /// The plane value of cell `i` at grid vertex `v`, anywhere in space (used to extrapolate
    /// planes to vertices that no covered cell touches).
    #[inline]
    pub fn value_at(&self, i: usize, grid: &Grid, v: UVec3) -> f32 {
        let c = grid.cell_center(crate::grid::unpack(self.keys[i]));
        let x = grid.vertex_pos(v);
        ((x - c).dot(self.normals[i].as_dvec3()) + f64::from(self.center_values[i])) as f32
    }
}

/// Lifts every token of `tokens` onto the decode grid `grid`, whose resolution must be a
/// multiple of every token level. Fails when two tokens cover the same cell.
pub fn lift(tokens: &TokenSet, grid: Grid) -> Result<LiftedCells> {
    let levels = &tokens.meta.levels;
    if let Some(&r) = levels.iter().find(|&&r| !grid.res().is_multiple_of(r)) {
        return Err(Error::options(format!(
            "decode resolution {} is not a multiple of token level {r}",
            grid.res()
        )));
    }
    let wall_eps = tokens.meta.pivot.wall_eps;
    // Per token: voxel, subdivision factor, normal, value at the voxel centre, moved.
    type Plane = (UVec3, u32, Vec3, f32, bool);
    let per_token: Vec<Option<Plane>> = (0..tokens.len())
        .into_par_iter()
        .map(|t| {
            let r = levels[usize::from(tokens.levels[t])];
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
            let lo = level.vertex_pos(idx);
            let tol = 0.25 * wall_eps * level.h();
            let on_wall = |a: usize| {
                let (x, l) = (pd[a], lo[a]);
                (x - (l + wall_eps * level.h())).abs() <= tol
                    || (x - (l + (1.0 - wall_eps) * level.h())).abs() <= tol
            };
            // Pushed off the centre by exactly `center_eps · h` (within f32 rounding).
            let off_center = (dist - tokens.meta.pivot.center_eps * level.h()).abs()
                <= 0.05 * tokens.meta.pivot.center_eps * level.h();
            let moved = (0..3).any(on_wall) || off_center;
            Some((idx, grid.res() / r, n.as_vec3(), (s * dist) as f32, moved))
        })
        .collect();

    let degenerate_tokens = per_token.iter().filter(|t| t.is_none()).count();
    let fine_h = grid.h();
    let mut cells: Vec<(u64, Vec3, f32, bool)> = if per_token.iter().flatten().all(|t| t.1 == 1) {
        per_token.iter().flatten().map(|&(idx, _, n, d, moved)| (pack(idx), n, d, moved)).collect()
    } else {
        per_token
            .par_iter()
            .flatten()
            .flat_map_iter(|&(idx, m, n, d_center, moved)| {
                let coarse_c = (idx.as_dvec3() + 0.5) * (fine_h * f64::from(m)) - 0.5;
                let base = idx * m;
                (0..m * m * m).map(move |q| {
                    let fine = base + UVec3::new(q % m, (q / m) % m, q / (m * m));
                    let fine_c = (fine.as_dvec3() + 0.5) * fine_h - 0.5;
                    let value =
                        ((fine_c - coarse_c).dot(n.as_dvec3()) + f64::from(d_center)) as f32;
                    (pack(fine), n, value, moved)
                })
            })
            .collect()
    };
    if !cells.is_sorted_by_key(|c| c.0) {
        cells.par_sort_unstable_by_key(|c| c.0);
    }
    if let Some(w) = cells.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(Error::token(format!(
            "two tokens cover the same decode cell {}",
            crate::grid::unpack(w[0].0)
        )));
    }
    Ok(LiftedCells {
        keys: cells.iter().map(|c| c.0).collect(),
        normals: cells.iter().map(|c| c.1).collect(),
        center_values: cells.iter().map(|c| c.2).collect(),
        moved: cells.iter().map(|c| c.3).collect(),
        degenerate_tokens,
    })
}
