//! What the host computes between GPU passes, always with `p2v-core`'s CPU functions so that
//! every decision equals the CPU decoder's:
//!
//! - the planes of tokens whose GPU record was too close to a threshold to trust
//!   (`lift::lift_token`);
//! - the values of vertices whose GPU value was too close to the snap threshold
//!   (`field::vertex_value` over the vertex's incident cells);
//! - crack closing (`field::crack_sign_fixes`, `field::grow_cracks`, `field::ring_value`) over
//!   the covered cells read back from the device.

use p2v_core::TokenSet;
use p2v_core::decode::cube::CORNER_OFFSETS;
use p2v_core::decode::field::Averaging;
use p2v_core::decode::field::{CrackField, Planes, corner_values, vertex_value};
use p2v_core::decode::label::ALL_CELLS;
use p2v_core::decode::lift::{CellPlane, TokenPlane, fine_cell_value, lift_token};
use p2v_core::geom::grid::CellIndex;
use p2v_core::geom::grid::{Grid, pack, unpack};
use p2v_core::glam::UVec3;
use rustc_hash::FxHashMap;

use crate::shaders::{
    GpuTokenPlane, INFO_COVERED, INFO_TOKEN, PLANE_MOVED, PLANE_VALID, UNCERTAIN_WORDS,
};

/// The GPU record of the CPU's plane of token `t` (flags 0: no plane).
pub fn token_record(tokens: &TokenSet, t: usize, grid: Grid) -> GpuTokenPlane {
    match lift_token(tokens, t, grid) {
        Some(p) => GpuTokenPlane {
            normal: p.normal.to_array(),
            center_value: p.center_value,
            cell: p.cell.to_array(),
            flags: p.factor | PLANE_VALID | if p.moved { PLANE_MOVED } else { 0 },
        },
        None => GpuTokenPlane::default(),
    }
}

/// The CPU plane of decode cell `cell`, covered by token `t`.
fn cell_plane(tokens: &TokenSet, t: usize, grid: Grid, cell: UVec3) -> Option<CellPlane> {
    let plane: TokenPlane = lift_token(tokens, t, grid)?;
    Some(CellPlane {
        normal: plane.normal,
        center_value: fine_cell_value(&plane, cell, grid),
        moved: plane.moved,
    })
}

/// The token of a cell info word, if the cell is covered.
fn covering_token(info: u32) -> Option<usize> {
    (info != u32::MAX && info & INFO_COVERED != 0).then_some((info & INFO_TOKEN) as usize)
}

/// The planes of the (at most 8) covered cells around one vertex, from an uncertain-vertex
/// record of `shaders/average_field.wgsl`.
struct IncidentPlanes<'a> {
    tokens: &'a TokenSet,
    grid: Grid,
    vertex: UVec3,
    infos: [u32; 8],
}

impl Planes for IncidentPlanes<'_> {
    fn plane(&self, cell: UVec3) -> Option<CellPlane> {
        let corner = CORNER_OFFSETS
            .iter()
            .position(|o| cell + UVec3::from(o.map(u32::from)) == self.vertex)?;
        let t = covering_token(self.infos[corner])?;
        cell_plane(self.tokens, t, self.grid, cell)
    }
}

/// The exact values of the uncertain vertices of `records` (words of
/// `shaders/average_field.wgsl`): `(slab vertex index, vertex key, value)`.
pub fn exact_vertex_values(
    tokens: &TokenSet,
    grid: Grid,
    averaging: Averaging,
    records: &[u32],
) -> Vec<(u32, u64, f32)> {
    records
        .chunks_exact(UNCERTAIN_WORDS)
        .map(|r| {
            let key = u64::from(r[1]) | (u64::from(r[2]) << 32);
            let vertex = unpack(key);
            let infos = std::array::from_fn(|d| r[3 + d]);
            let planes = IncidentPlanes { tokens, grid, vertex, infos };
            (r[0], key, vertex_value(&planes, grid, vertex, averaging, ALL_CELLS).unwrap_or(0.0))
        })
        .collect()
}

/// The covered cells of the whole grid as read back from the device (keys ascending, with
/// their info words), and the CPU planes of their tokens: what crack closing reads.
pub struct HostCells<'a> {
    tokens: &'a TokenSet,
    grid: Grid,
    averaging: Averaging,
    keys: Vec<u64>,
    infos: Vec<u32>,
    index: CellIndex,
}

impl<'a> HostCells<'a> {
    /// The cells `keys` (ascending) with info words `infos`.
    pub fn new(
        tokens: &'a TokenSet,
        grid: Grid,
        averaging: Averaging,
        keys: Vec<u64>,
        infos: Vec<u32>,
    ) -> Self {
        let index = CellIndex::new(grid.res(), &keys);
        HostCells { tokens, grid, averaging, keys, infos, index }
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.keys.len()
    }
}

impl Planes for HostCells<'_> {
    fn plane(&self, cell: UVec3) -> Option<CellPlane> {
        let i = self.index.find(&self.keys, cell)?;
        cell_plane(self.tokens, covering_token(self.infos[i])?, self.grid, cell)
    }
}

impl CrackField for HostCells<'_> {
    fn is_meshed(&self, cell: UVec3) -> bool {
        self.index.find(&self.keys, cell).is_some()
    }

    fn vertex_value(&self, v: UVec3) -> Option<f32> {
        vertex_value(self, self.grid, v, self.averaging, ALL_CELLS)
    }
}

/// [`HostCells`] with the vertex values that `field::crack_sign_fixes` set.
pub struct FixedCells<'a> {
    cells: &'a HostCells<'a>,
    fixes: FxHashMap<u64, f32>,
}

impl<'a> FixedCells<'a> {
    /// `cells` with the values `fixes` (vertex key, value) in place of their own.
    pub fn new(cells: &'a HostCells<'a>, fixes: &[(u64, f32)]) -> Self {
        FixedCells { cells, fixes: fixes.iter().copied().collect() }
    }
}

impl CrackField for FixedCells<'_> {
    fn is_meshed(&self, cell: UVec3) -> bool {
        self.cells.is_meshed(cell)
    }

    fn vertex_value(&self, v: UVec3) -> Option<f32> {
        match self.fixes.get(&pack(v)) {
            Some(&x) => Some(x),
            None => self.cells.vertex_value(v),
        }
    }
}

/// The cells `cells` (keys) with their 8 corner values in `field`: a crack-closing frontier.
pub fn frontier(cells: &[u64], field: &impl CrackField) -> Vec<(u64, [f32; 8])> {
    cells.iter().map(|&c| (c, corner_values(field, c))).collect()
}

/// Packed key of a vertex given as two words, low first.
pub fn key_of(words: [u32; 2]) -> u64 {
    u64::from(words[0]) | (u64::from(words[1]) << 32)
}
