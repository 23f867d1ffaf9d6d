//! Crossing cells (SPEC §4): the decode cells whose corners change sign in the averaged field,
//! with their exact corner values, found token by token instead of lifting every covered cell.
//!
//! Lifting a token of factor `m` (decode cells per voxel edge) covers `m³` decode cells, but
//! the surface crosses about `m²` of them, and marching cubes and crack closing only act where
//! corner signs differ. [`TokenGrid`] finds the token that covers any decode cell in constant
//! time, so [`crossing_cells`] can take each token's voxel on its own: the planes of its cells
//! and of the one-cell shell around it, the averaged field at the `(m + 1)³` grid vertices of
//! the voxel — the same planes in the same corner order as [`crate::decode::field::vertex_value`], so
//! the same values to the bit — and the cells whose corner signs differ.
//! [`crate::decode::field::crossing_field`] makes the field of those cells and closes cracks reading
//! the cells left out through the [`TokenGrid`]; the decoded mesh is the one
//! [`crate::decode::field::vertex_field`] gives over every lifted cell (tests hold them equal).
//!
//! Cost: `O(N (m + 2)³)` for `N` tokens of factor `m`: the plane values at the centres of their
//! `m³` cells once, one table lookup per shell cell, 8 values per voxel vertex; then a counting
//! sort of each slab's crossing cells. Memory: a token index per voxel of every macro-block with
//! tokens and a value per covered cell, instead of a plane and 8 corner indices per cell.

use glam::{IVec3, UVec3};
use rayon::prelude::*;

use crate::decode::cube::CORNER_OFFSETS;
use crate::decode::field::{Averaging, Crossing, FACES, Mean, Planes, snap_zero};
use crate::decode::label::CoveredRuns;
use crate::decode::lift::{CellPlane, TokenPlane, corner_offset, fine_cell_value};
use crate::error::{Error, Result};
use crate::format::BlockMap;
use crate::format::TokenSet;
use crate::geom::grid::{Grid, pack, unpack};

/// Voxels per tile edge for tokens of one level without a block map.
const TILE_VOXELS: u32 = 8;

/// No token, no tile.
const NONE: u32 = u32::MAX;

/// Which token covers each decode cell, in constant time: the decode grid is cut into tiles
/// (a pyramid's macro-blocks, whose tokens share a level; cubes of 8³ voxels for
/// tokens of one level), and each tile with tokens has a dense table of its voxels.
pub struct TokenGrid<'a> {
    planes: &'a [Option<TokenPlane>],
    grid: Grid,
    /// Decode cells per tile edge.
    tile: Divisor,
    /// Tiles per axis.
    tiles: u32,
    /// Per tile: its first slot ([`NONE`] when empty), and its voxels' edge in decode cells.
    tile_info: Vec<(u32, Divisor)>,
    /// Per voxel of a tile with tokens: the index in `planes` of its token, or [`NONE`].
    slots: Vec<u32>,
    /// Per token: its plane's [`corner_offset`]s on the decode grid, and whether it moved.
    corners: Vec<([f32; 8], bool)>,
    /// Per token: where its cells' centre values start in `cell_values`.
    first_cell: Vec<u32>,
    /// The plane values at the centres of every token's decode cells ([`fine_cell_value`]),
    /// token by token, each voxel's cells `x`-major.
    cell_values: Vec<f32>,
    covered: usize,
}

/// Division by a tile or voxel edge, millions of times per decode: a shift for powers of two
/// (every preset's), else a division.
#[derive(Debug, Clone, Copy)]
struct Divisor {
    d: u32,
    shift: Option<u32>,
}

impl Divisor {
    fn new(d: u32) -> Self {
        Divisor { d, shift: d.is_power_of_two().then(|| d.trailing_zeros()) }
    }

    #[inline]
    fn div(self, v: UVec3) -> UVec3 {
        match self.shift {
            Some(s) => v >> s,
            None => v / self.d,
        }
    }
}

impl<'a> TokenGrid<'a> {
    /// The lookup for `planes`, the planes of `tokens` on the decode grid `grid`
    /// ([`crate::decode::lift::lift_tokens`]). `None` for tokens of several levels without a block map,
    /// whose cells do not say which level covers them. Fails when two tokens cover the same
    /// cell, as [`crate::decode::lift::lift_cells`] does.
    pub fn new(
        tokens: &TokenSet,
        planes: &'a [Option<TokenPlane>],
        grid: Grid,
    ) -> Result<Option<TokenGrid<'a>>> {
        let res = grid.res();
        let factor_of = |level: u8| res / tokens.meta.levels[usize::from(level)];
        let single = tokens.levels.first().copied().unwrap_or(0);
        // Decode cells per tile edge, and each tile's factor (0 for a tile without tokens).
        let (tile, factors): (u32, Vec<u32>) = match &tokens.block_map {
            Some(map) => (
                res / map.blocks(),
                map.as_slice()
                    .iter()
                    .map(|&l| if l == BlockMap::INACTIVE { 0 } else { factor_of(l) })
                    .collect(),
            ),
            None if tokens.levels.iter().all(|&l| l == single) => {
                let m = factor_of(single);
                let tile = (m * TILE_VOXELS).min(res);
                let tiles = res.div_ceil(tile);
                let mut factors = vec![0; (tiles as usize).pow(3)];
                for plane in planes.iter().flatten() {
                    factors[flat(plane.cell * m / tile, tiles)] = m;
                }
                (tile, factors)
            }
            None => return Ok(None),
        };
        let tiles = res.div_ceil(tile);
        let mut next = 0u32;
        let tile_info: Vec<(u32, Divisor)> = factors
            .iter()
            .map(|&m| {
                if m == 0 {
                    return (NONE, Divisor::new(1));
                }
                let first = next;
                next += (tile / m).pow(3);
                (first, Divisor::new(m))
            })
            .collect();
        let mut slots = vec![NONE; next as usize];
        let tile = Divisor::new(tile);
        let mut covered = 0;
        for (t, plane) in planes.iter().enumerate() {
            let Some(plane) = plane else { continue };
            let lo = plane.cell * plane.factor;
            let (first, m) = tile_info[flat(tile.div(lo), tiles)];
            if first == NONE || m.d != plane.factor {
                // A token outside the tiles of its level: the block map does not describe the
                // tokens (validation rules this out for files).
                return Ok(None);
            }
            let slot = first as usize + slot_in_tile(lo, tile, m);
            if slots[slot] != NONE {
                return Err(Error::token(format!("two tokens cover the same decode cell {lo}")));
            }
            slots[slot] = t as u32;
            covered += (plane.factor as usize).pow(3);
        }
        let mut first_cell = Vec::with_capacity(planes.len());
        let mut total = 0u32;
        for plane in planes {
            first_cell.push(total);
            total += plane.map_or(0, |p| p.factor.pow(3));
        }
        let mut cell_values = vec![0.0f32; total as usize];
        let mut rest = &mut cell_values[..];
        let mut own: Vec<(&TokenPlane, &mut [f32])> = Vec::with_capacity(planes.len());
        for plane in planes.iter().flatten() {
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(plane.factor.pow(3) as usize);
            own.push((plane, head));
            rest = tail;
        }
        own.into_par_iter().for_each(|(plane, values)| {
            let m = plane.factor;
            let lo = plane.cell * m;
            for (i, value) in values.iter_mut().enumerate() {
                let i = i as u32;
                let local = UVec3::new(i / (m * m), i / m % m, i % m);
                *value = fine_cell_value(plane, lo + local, grid);
            }
        });
        let h = grid.h() as f32;
        let corners = planes
            .par_iter()
            .map(|p| match p {
                Some(p) => (std::array::from_fn(|c| corner_offset(p.normal, c, h)), p.moved),
                None => ([0.0; 8], false),
            })
            .collect();
        Ok(Some(TokenGrid {
            planes,
            grid,
            tile,
            tiles,
            tile_info,
            slots,
            corners,
            first_cell,
            cell_values,
            covered,
        }))
    }

    /// The index of the token that covers decode cell `cell` (on the grid).
    #[inline]
    fn token_index(&self, cell: UVec3) -> Option<u32> {
        self.voxel(cell).map(|v| v.token)
    }

    /// The token that covers decode cell `cell` (on the grid), and the value of its plane at
    /// the cell's centre.
    #[inline]
    fn covering(&self, cell: UVec3) -> Option<(u32, f32)> {
        let v = self.voxel(cell)?;
        Some((v.token, self.cell_values[v.value_index(cell)]))
    }

    /// The voxel of the token that covers decode cell `cell` (on the grid).
    #[inline]
    fn voxel(&self, cell: UVec3) -> Option<Voxel> {
        let (first, m) = self.tile_info[flat(self.tile.div(cell), self.tiles)];
        if first == NONE {
            return None;
        }
        let token = self.slots[first as usize + slot_in_tile(cell, self.tile, m)];
        if token == NONE {
            return None;
        }
        let lo = m.div(cell) * m.d;
        Some(Voxel { lo, m: m.d, token, first_value: self.first_cell[token as usize] })
    }

    /// The token that covers decode cell `cell`.
    #[inline]
    pub fn token(&self, cell: UVec3) -> Option<&'a TokenPlane> {
        if cell.max_element() >= self.grid.res() {
            return None;
        }
        self.planes[self.token_index(cell)? as usize].as_ref()
    }

    /// Decode cells the tokens cover.
    pub fn covered_cells(&self) -> usize {
        self.covered
    }

    /// The decode cells the tokens cover, as runs: each token's `m³` block of cells.
    pub fn covered_runs(&self) -> CoveredRuns {
        let blocks: Vec<(UVec3, u32)> =
            self.planes.iter().flatten().map(|p| (p.cell * p.factor, p.factor)).collect();
        CoveredRuns::from_blocks(self.grid.res(), &blocks)
    }
}

/// A token's voxel on the decode grid: its lowest cell, its edge, and where its cells' values
/// start in [`TokenGrid`]'s table.
#[derive(Debug, Clone, Copy)]
struct Voxel {
    lo: UVec3,
    m: u32,
    token: u32,
    first_value: u32,
}

impl Voxel {
    #[inline]
    fn contains(&self, cell: UVec3) -> bool {
        cell.cmpge(self.lo).all() && cell.cmplt(self.lo + self.m).all()
    }

    /// Where the value of its cell `cell` is in [`TokenGrid`]'s table.
    #[inline]
    fn value_index(&self, cell: UVec3) -> usize {
        let l = cell - self.lo;
        (self.first_value + (l.x * self.m + l.y) * self.m + l.z) as usize
    }
}

/// Whether the crossing decode serves `tokens` on a decode grid of resolution `res`: some token
/// spans several decode cells (below that, every covered cell is a crossing cell or nearly), and
/// [`TokenGrid`] can say which level covers each cell (a block map, or tokens of one level).
pub fn serves(tokens: &TokenSet, res: u32) -> bool {
    let used = tokens.tokens_per_level();
    let spans = tokens.meta.levels.iter().zip(&used).any(|(&r, &n)| n > 0 && res > r);
    let one_level = tokens.levels.iter().all(|&l| Some(&l) == tokens.levels.first());
    spans && (tokens.block_map.is_some() || one_level)
}

/// Flat index of tile `t` of a grid of `tiles³` tiles.
#[inline]
fn flat(t: UVec3, tiles: u32) -> usize {
    let n = tiles as usize;
    (t.x as usize * n + t.y as usize) * n + t.z as usize
}

/// The slot of decode cell `cell` within its tile (edge `tile`), whose voxels have edge `m`.
#[inline]
fn slot_in_tile(cell: UVec3, tile: Divisor, m: Divisor) -> usize {
    let local = m.div(cell - tile.div(cell) * tile.d);
    // Voxels per tile edge, without a division: the tile's edge over the voxel's.
    let k = match (tile.shift, m.shift) {
        (Some(a), Some(b)) => 1usize << (a - b),
        _ => (tile.d / m.d) as usize,
    };
    (local.x as usize * k + local.y as usize) * k + local.z as usize
}

impl Planes for TokenGrid<'_> {
    #[inline]
    fn plane(&self, cell: UVec3) -> Option<CellPlane> {
        if cell.max_element() >= self.grid.res() {
            return None;
        }
        let (t, center_value) = self.covering(cell)?;
        let plane = self.planes[t as usize].as_ref()?;
        Some(CellPlane { normal: plane.normal, center_value, moved: plane.moved })
    }

    #[inline]
    fn covers(&self, cell: UVec3) -> bool {
        self.token(cell).is_some()
    }

    /// As the trait's, with one lookup per voxel rather than per cell: a token spans several
    /// cells around most vertices that it touches.
    fn corner_planes(&self, v: UVec3, res: u32, cells: u8) -> [Option<CellPlane>; 8] {
        let mut last: Option<Voxel> = None;
        std::array::from_fn(|corner| {
            let o = UVec3::from(CORNER_OFFSETS[corner].map(u32::from));
            if cells & (1 << corner) == 0 || v.cmplt(o).any() || (v - o).max_element() >= res {
                return None;
            }
            let cell = v - o;
            let voxel = match last {
                Some(voxel) if voxel.contains(cell) => voxel,
                _ => {
                    let voxel = self.voxel(cell)?;
                    last = Some(voxel);
                    voxel
                }
            };
            let plane = self.planes[voxel.token as usize].as_ref()?;
            let center_value = self.cell_values[voxel.value_index(cell)];
            Some(CellPlane { normal: plane.normal, center_value, moved: plane.moved })
        })
    }
}

/// The crossing cells of the tokens of `cells` and the cracks beside them ([`Crossing`]).
///
/// Tokens are taken in slabs of the decode grid as wide as a voxel of every factor, in
/// parallel; each slab's cells are sorted on their own, so the slabs give the order.
pub fn crossing_cells(cells: &TokenGrid<'_>, averaging: Averaging) -> Crossing {
    let planes = cells.planes;
    let res = cells.grid.res();
    let width = planes
        .iter()
        .flatten()
        .map(|t| t.factor)
        .try_fold(1u32, |w, m| {
            let l = w / gcd(w, m) * m;
            (l <= res).then_some(l)
        })
        .filter(|&w| res.is_multiple_of(w))
        .unwrap_or(res);
    let mut order: Vec<u32> =
        (0..planes.len() as u32).filter(|&t| planes[t as usize].is_some()).collect();
    let low_x = |t: u32| planes[t as usize].map_or(0, |p| p.cell.x * p.factor);
    // Voxels in key order of their lowest cell: neighbours come close together.
    order.par_sort_unstable_by_key(|&t| planes[t as usize].map_or(0, |p| pack(p.cell * p.factor)));
    let slabs: Vec<Scratch> = (0..res / width)
        .into_par_iter()
        .map(|s| {
            let first = order.partition_point(|&t| low_x(t) < s * width);
            let last = order.partition_point(|&t| low_x(t) < (s + 1) * width);
            let mut scratch = Scratch::default();
            // About as many crossing cells as the voxels' cells across one face.
            let cells_across: usize = order[first..last]
                .iter()
                .filter_map(|&t| planes[t as usize])
                .map(|p| (p.factor as usize).pow(2))
                .sum();
            scratch.found.reserve(cells_across * 3 / 2);
            for &t in &order[first..last] {
                token_crossing(t, cells, averaging, &mut scratch);
            }
            scratch.found = sort_slab(&scratch.found, s * width, width, res);
            scratch
        })
        .collect();
    let mut cracked: Vec<u64> = slabs.iter().flat_map(|s| s.cracked.iter().copied()).collect();
    cracked.par_sort_unstable();
    cracked.dedup();
    let mut found = Vec::with_capacity(slabs.iter().map(|s| s.found.len()).sum());
    for s in &slabs {
        found.extend_from_slice(&s.found);
    }
    Crossing { cells: found, cracked, covered: cells.covered_runs() }
}

/// The cells `cells` of the slab of `width` decode slabs from `x0` sorted by key: counted
/// into rows `(x, y)`, then each short row sorted by `z`.
fn sort_slab(cells: &[(u64, [f32; 8])], x0: u32, width: u32, res: u32) -> Vec<(u64, [f32; 8])> {
    let row = |key: u64| {
        let c = unpack(key);
        ((c.x - x0) * res + c.y) as usize
    };
    let mut starts = vec![0usize; (width * res) as usize + 1];
    for c in cells {
        starts[row(c.0) + 1] += 1;
    }
    for r in 0..starts.len() - 1 {
        starts[r + 1] += starts[r];
    }
    let mut sorted = vec![(0, [0.0; 8]); cells.len()];
    let mut next = starts.clone();
    for &c in cells {
        let r = row(c.0);
        sorted[next[r]] = c;
        next[r] += 1;
    }
    for r in starts.windows(2) {
        sorted[r[0]..r[1]].sort_unstable_by_key(|c| c.0);
    }
    sorted
}

/// Greatest common divisor.
fn gcd(a: u32, b: u32) -> u32 {
    if b == 0 { a } else { gcd(b, a % b) }
}

/// Buffers reused from token to token.
#[derive(Default)]
struct Scratch {
    /// Per cell of the voxel and its one-cell shell, `(m + 2)³`: the value at the cell's centre
    /// of the plane that covers it, and that plane's token ([`NONE`] where none does).
    window: Vec<(f32, u32)>,
    /// Field values at the voxel's grid vertices, `(m + 1)³`.
    lattice: Vec<f32>,
    /// Corner signs of the lattice, 1 for negative.
    negative: Vec<u8>,
    found: Vec<(u64, [f32; 8])>,
    cracked: Vec<u64>,
}

/// Appends the crossing cells of token `t`'s voxel to `scratch.found`, and the uncovered cells
/// across their sign-changing faces to `scratch.cracked`.
fn token_crossing(t: u32, cells: &TokenGrid<'_>, averaging: Averaging, scratch: &mut Scratch) {
    let Some(plane) = &cells.planes[t as usize] else { return };
    let grid = cells.grid;
    let h = grid.h() as f32;
    let m = plane.factor as usize;
    let lo = plane.cell * plane.factor;
    let res = grid.res() as i32;
    let w = m + 2;
    let window = &mut scratch.window;
    window.clear();
    window.resize(w * w * w, (0.0, NONE));
    // The voxel's own cells, `x`-major in both.
    let own = &cells.cell_values[cells.first_cell[t as usize] as usize..][..m * m * m];
    for (i, row) in own.chunks_exact(m).enumerate() {
        let at = ((i / m + 1) * w + i % m + 1) * w + 1;
        for (slot, &value) in window[at..at + m].iter_mut().zip(row) {
            *slot = (value, t);
        }
    }
    // The shell: the cells beside the voxel, from their tokens. Runs of them lie in one
    // neighbouring voxel, whose token is kept from the last lookup.
    let base = lo.as_ivec3() - 1;
    let mut last: Option<Voxel> = None;
    for i in 0..w {
        for j in 0..w {
            let side = i == 0 || i == w - 1 || j == 0 || j == w - 1;
            let step = if side { 1 } else { w - 1 };
            for k in (0..w).step_by(step) {
                let cell = base + IVec3::new(i as i32, j as i32, k as i32);
                if cell.min_element() < 0 || cell.max_element() >= res {
                    continue;
                }
                let cell = cell.as_uvec3();
                let voxel = match last {
                    Some(v) if v.contains(cell) => Some(v),
                    _ => cells.voxel(cell),
                };
                if let Some(v) = voxel {
                    window[(i * w + j) * w + k] = (cells.cell_values[v.value_index(cell)], v.token);
                    last = voxel;
                }
            }
        }
    }
    let n = m + 1;
    let lattice = &mut scratch.lattice;
    lattice.clear();
    // The cell that has vertex `(a, b, c)` as its corner `d` is window cell
    // `(a, b, c) + 1 - o_d`.
    let cell_at = CORNER_OFFSETS.map(|o| {
        ((1 - usize::from(o[0])) * w + (1 - usize::from(o[1]))) * w + (1 - usize::from(o[2]))
    });
    for a in 0..n {
        for b in 0..n {
            let row = (a * w + b) * w;
            for c in 0..n {
                let mut mean = Mean::default();
                for (corner, &at) in cell_at.iter().enumerate() {
                    let (value, q) = window[row + c + at];
                    if q != NONE {
                        let (offsets, moved) = &cells.corners[q as usize];
                        mean.add(value + offsets[corner], *moved);
                    }
                }
                lattice.push(snap_zero(mean.get(averaging).unwrap_or(0.0), h));
            }
        }
    }
    // Corner signs first (bit of `cell_case`): most cells have corners of one sign.
    let negative = &mut scratch.negative;
    negative.clear();
    negative.extend(lattice.iter().map(|&x| u8::from(x < 0.0)));
    let corner_at =
        CORNER_OFFSETS.map(|o| (usize::from(o[0]) * n + usize::from(o[1])) * n + usize::from(o[2]));
    for a in 0..m {
        for b in 0..m {
            for c in 0..m {
                let first = (a * n + b) * n + c;
                let count: u8 = corner_at.iter().map(|&d| negative[first + d]).sum();
                if count == 0 || count == 8 {
                    continue;
                }
                let local = UVec3::new(a as u32, b as u32, c as u32);
                let values = corner_at.map(|d| lattice[first + d]);
                scratch.found.push((pack(lo + local), values));
                // Uncovered cells across sign-changing faces.
                for (corners, off) in &FACES {
                    let neg = corners.iter().filter(|&&d| values[d] < 0.0).count();
                    let beside = local.as_ivec3() + 1 + IVec3::from(*off);
                    let cell = base + beside;
                    if neg == 0 || neg == 4 || cell.min_element() < 0 || cell.max_element() >= res {
                        continue;
                    }
                    let [x, y, z] = beside.to_array().map(|a| a as usize);
                    if window[(x * w + y) * w + z].1 == NONE {
                        scratch.cracked.push(pack(cell.as_uvec3()));
                    }
                }
            }
        }
    }
}
