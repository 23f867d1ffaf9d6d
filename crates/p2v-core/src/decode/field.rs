//! The vertex-consistent field (SPEC §3) and closure: plane values averaged per grid vertex
//! over the covered cells that touch it, then made to follow a labelling of the whole grid
//! (default) or, by the older rules, the set of meshed cells grown until the surface can no
//! longer leave it.
//!
//! **Averaging.** `D(v)` is the mean of `(v - p_i)·n_i` over the covered cells incident to `v`.
//! With [`Averaging::PreferUnmoved`] (default) a vertex that touches any cell whose pivot the
//! encoder did not move averages over those cells only: their planes are the true tangent
//! planes, a moved pivot's plane is not (see [`crate::encode::pivot`]). A prototype measured this close
//! to exact signed distances on the same cells.
//!
//! **Labels (default, [`CrackRule::Label`]).** Closure is fixed before geometry
//! ([`crate::decode::label`]): every grid vertex gets a binary inside/outside label (regions of
//! uncovered cells as a whole, by a vote of the averaged values around them; the outside of the
//! grid outside; a covered-cell vertex takes the label of the regions it touches, or its own
//! sign where they disagree), the values follow the labels (a vertex of the other sign gets
//! [`crate::decode::label::FIXED_MAGNITUDE`]` · h` on its label's side), and the uncovered cells
//! with corners of both labels, all at conflict vertices, are added. **Invariant:** the signs
//! of the field's values are a binary labelling of the whole grid, outside on its border, and
//! every cell with both labels is meshed; the face-consistent table of [`crate::decode::cube`]
//! cuts each face by its corner labels alone, so each triangle edge on a cell face is shared by
//! the two cells of that face and each interior diagonal by two triangles of one cell. Marching
//! cubes on such a field is closed, manifold along edges and consistently oriented for every
//! token set, with no bound to hit and no step that deletes triangles afterwards.
//!
//! **Older crack rules** (kept for comparison). Wherever the averaged field changes sign across
//! a face between a meshed and an unmeshed cell, marching cubes would stop at that face and
//! leave a hole. Each round adds every
//! unmeshed cell across such a face; a corner of an added cell that no covered cell touches gets
//! the mean plane value of the covered cells in the nearest ring around it (ring 1, 2, … up to
//! [`FieldOptions::max_ring`]), a function of the vertex alone, so every cell reads the same
//! value there. When a round adds nothing, no sign change faces an unmeshed cell and the marching
//! cubes surface is closed. Growth is bounded (rounds and added cells): planes extrapolated past
//! a sharp edge or a sign-inconsistent region can otherwise grow sheets without end; hitting a
//! bound is reported in [`FieldStats::cracks_left`]. With [`CrackRule::FixSigns`] the border
//! vertices first take the sign of the uncovered cells they touch ([`fix_crack_signs`]), and
//! growth closes what that leaves. Neither is closed for every token set (thin plates,
//! overlapping bodies, noisy signs, dropped tokens leave holes).
//!
//! **Steps**, named for the GPU stages of `p2v-gpu` they are the CPU twins of:
//! [`average_field`] (`shaders/average_field.wgsl`; one vertex: [`vertex_value`]), and crack
//! closing as [`crack_candidates`] (`shaders/crack_candidates.wgsl`: the cells across
//! sign-changing faces), then [`crack_sign_fixes`] and [`grow_cracks`] (which the GPU decoder
//! runs on the host too). [`crossing_field`] makes the same field from the crossing cells alone
//! ([`crate::decode::crossing`]). The planes of covered cells are read through [`Planes`] and the field
//! being closed through [`CrackField`], so the GPU decoder runs the same code over cells it
//! reads back from the device; labels read the covered cells as runs
//! ([`crate::decode::label::CoveredRuns`]), which each path makes from what it has (the lifted
//! keys, the tokens' blocks, the keys read back from the device).
//!
//! Cost: `O(C log C)` for `C` cells (one sort of the corner keys), lookups through
//! [`CellIndex`] rows; parallel and deterministic.

use glam::{IVec3, UVec3};
use rayon::prelude::*;
use rustc_hash::{FxHashMap, FxHashSet};
use serde::{Deserialize, Serialize};

use crate::decode::cube::CORNER_OFFSETS;
use crate::decode::label::{
    ALL_CELLS, CoveredRuns, FIXED_MAGNITUDE, Grown, VOTE_SATURATION, label_fixes,
};
use crate::decode::lift::{CellPlane, LiftedCells};
use crate::geom::grid::CellIndex;
use crate::geom::grid::{Grid, pack, unpack};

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
    FixSigns,
    /// Label every grid vertex inside or outside first, regions of uncovered cells as a whole
    /// ([`crate::decode::label`]), and make the field follow the labels: closed, manifold and
    /// oriented for every token set.
    #[default]
    Label,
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
    /// [`CrackRule::Label`]: label the regions of the covered cells' closing, so that holes up
    /// to 2 cells wide in a shell of tokens do not join its inside to the outside (tokens a
    /// model predicts, whose shells have such holes); the hole cells whose corners have both
    /// labels are meshed. Off for the encoder's tokens, whose shells are whole: it would close
    /// gaps of 1–2 cells between surfaces.
    #[serde(default)]
    pub close_holes: bool,
}

impl Default for FieldOptions {
    fn default() -> Self {
        FieldOptions {
            averaging: Averaging::PreferUnmoved,
            cracks: CrackRule::default(),
            max_rounds: 16,
            max_grown_fraction: 0.25,
            max_ring: 4,
            close_holes: false,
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
    /// Regions of uncovered cells, the outside of the grid included ([`CrackRule::Label`]).
    pub regions: usize,
    /// Vertices that touch regions of both labels ([`CrackRule::Label`]): where cells grow.
    pub conflict_vertices: usize,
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
        let h = grid.h() as f32;
        let (vertices, vertex_index, cell_vertices, values) = corner_table(
            grid,
            &cells,
            |_: &mut (), _, _| {},
            |v, _| snap_zero(value(unpack(v)), h),
        );
        let covered = vec![true; cells.len()];
        let stats = FieldStats { covered_cells: cells.len(), ..FieldStats::default() };
        Field { grid, cells, covered, cell_vertices, vertices, values, stats, vertex_index }
    }
}

/// The sorted unique corner vertices of `cells` (sorted, unique), their index, each cell's 8
/// corner indices and each vertex's value, by an 8-way merge: for each corner offset `δ` the
/// keys `cell + pack(δ)` are sorted because `cells` is, so no sort is needed. A vertex's value
/// is `value(key, acc)` after `add(acc, cell, corner)` has seen each of its cell corners in
/// corner order (deterministic sums).
///
/// The merge runs in parallel over chunks of whole `x` slabs. A chunk owns the vertices and
/// cells of its slabs; it also merges the cells of the slab before it (their corners reach its
/// first vertex slab) and the vertices of the slab after it, which the next chunk numbers
/// first and in the same order, so that its cells' corner indices are known without waiting.
fn corner_table<A: Default>(
    grid: Grid,
    cells: &[u64],
    add: impl Fn(&mut A, usize, usize) + Sync,
    value: impl Fn(u64, &A) -> f32 + Sync,
) -> (Vec<u64>, CellIndex, Vec<[u32; 8]>, Vec<f32>) {
    let offsets: [u64; 8] = CORNER_OFFSETS.map(|o| pack(UVec3::from(o.map(u32::from))));
    let slab = |x: u32| pack(UVec3::new(x, 0, 0));
    let n = cells.len();
    // Chunks start at slabs, about `CHUNKS` of them with equal cell counts; the last one has
    // no end.
    const CHUNKS: usize = 64;
    let mut starts: Vec<u32> =
        (0..CHUNKS.min(n)).map(|i| unpack(cells[i * n / CHUNKS.min(n)]).x).collect();
    starts.dedup();
    if let Some(first) = starts.first_mut() {
        *first = 0;
    }
    // Each chunk writes the corner indices of its own cells, counted from its first vertex.
    let mut cell_vertices = vec![[0u32; 8]; n];
    let mut own_cells: Vec<(usize, &mut [[u32; 8]])> = Vec::with_capacity(starts.len());
    let mut rest = &mut cell_vertices[..];
    let mut first_cell = 0;
    for i in 0..starts.len() {
        let last_cell = starts.get(i + 1).map_or(n, |&x1| cells.partition_point(|&c| c < slab(x1)));
        let (head, tail) = rest.split_at_mut(last_cell - first_cell);
        own_cells.push((first_cell, head));
        rest = tail;
        first_cell = last_cell;
    }
    let chunks: Vec<(Vec<u64>, Vec<f32>)> = own_cells
        .par_iter_mut()
        .enumerate()
        .map(|(i, (first_cell, own))| {
            let own_lo = slab(starts[i]);
            let (own_hi, next_hi) = match starts.get(i + 1) {
                Some(&x1) => (slab(x1), slab(x1 + 1)),
                None => (u64::MAX, u64::MAX),
            };
            let first_cell = *first_cell;
            let own_range = first_cell..first_cell + own.len();
            let mut heads: [usize; 8] = offsets.map(|o| cells.partition_point(|&c| c + o < own_lo));
            // The key each head offers, `u64::MAX` once it has run out.
            let offer = |d: usize, h: usize| cells.get(h).map_or(u64::MAX, |&c| c + offsets[d]);
            let mut offers: [u64; 8] = std::array::from_fn(|d| offer(d, heads[d]));
            let mut vertices = Vec::with_capacity(own.len() * 3 / 2);
            let mut values = Vec::with_capacity(own.len() * 3 / 2);
            let mut next_slab = 0u32;
            loop {
                let min = offers.iter().fold(u64::MAX, |m, &k| m.min(k));
                if min >= next_hi {
                    break;
                }
                let own_vertex = min < own_hi;
                let vi = vertices.len() as u32 + next_slab;
                next_slab += u32::from(!own_vertex);
                let mut acc = A::default();
                for d in 0..8 {
                    if offers[d] == min {
                        let h = heads[d];
                        if own_range.contains(&h) {
                            own[h - first_cell][d] = vi;
                        }
                        if own_vertex {
                            add(&mut acc, h, d);
                        }
                        heads[d] = h + 1;
                        offers[d] = offer(d, h + 1);
                    }
                }
                if own_vertex {
                    vertices.push(min);
                    values.push(value(min, &acc));
                }
            }
            (vertices, values)
        })
        .collect();
    let mut base = 0u32;
    let bases: Vec<u32> = chunks
        .iter()
        .map(|c| {
            base += c.0.len() as u32;
            base - c.0.len() as u32
        })
        .collect();
    own_cells.into_par_iter().zip(&bases).for_each(|((_, own), &base)| {
        for cv in own.iter_mut() {
            *cv = cv.map(|v| v + base);
        }
    });
    let total = base as usize;
    let mut vertices = Vec::with_capacity(total);
    let mut values = Vec::with_capacity(total);
    for (v, x) in &chunks {
        vertices.extend_from_slice(v);
        values.extend_from_slice(x);
    }
    let vertex_index = CellIndex::new(grid.res() + 1, &vertices);
    (vertices, vertex_index, cell_vertices, values)
}

/// Running sums for [`Averaging`].
#[derive(Default, Clone, Copy)]
pub(crate) struct Mean {
    all: f64,
    all_n: u32,
    unmoved: f64,
    unmoved_n: u32,
}

impl Mean {
    pub(crate) fn add(&mut self, value: f32, moved: bool) {
        self.all += f64::from(value);
        self.all_n += 1;
        if !moved {
            self.unmoved += f64::from(value);
            self.unmoved_n += 1;
        }
    }

    pub(crate) fn get(&self, averaging: Averaging) -> Option<f32> {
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
pub(crate) const FACES: [([usize; 4], [i32; 3]); 6] = [
    ([0, 2, 4, 6], [-1, 0, 0]),
    ([1, 3, 5, 7], [1, 0, 0]),
    ([0, 1, 4, 5], [0, -1, 0]),
    ([2, 3, 6, 7], [0, 1, 0]),
    ([0, 1, 2, 3], [0, 0, -1]),
    ([4, 5, 6, 7], [0, 0, 1]),
];

/// Where the field reads the planes of the covered cells.
pub trait Planes: Sync {
    /// The plane of decode cell `cell` if a token covers it.
    fn plane(&self, cell: UVec3) -> Option<CellPlane>;

    /// Whether a token covers decode cell `cell`.
    fn covers(&self, cell: UVec3) -> bool {
        self.plane(cell).is_some()
    }

    /// The planes of the 8 cells that have grid vertex `v` as a corner, in [`CORNER_OFFSETS`]
    /// order: cell `v - offset` has `v` as its corner of that index. `None` for cells off the
    /// grid of resolution `res` or uncovered, and for those whose bit in `cells` is clear:
    /// the caller knows them uncovered ([`ALL_CELLS`] when it knows nothing), so they are
    /// not looked up.
    fn corner_planes(&self, v: UVec3, res: u32, cells: u8) -> [Option<CellPlane>; 8] {
        std::array::from_fn(|corner| {
            let o = UVec3::from(CORNER_OFFSETS[corner].map(u32::from));
            if cells & (1 << corner) == 0 || v.cmplt(o).any() || (v - o).max_element() >= res {
                return None;
            }
            self.plane(v - o)
        })
    }
}

/// The planes of [`LiftedCells`], found through a [`CellIndex`].
pub struct LiftedPlanes<'a> {
    lifted: &'a LiftedCells,
    index: CellIndex,
}

impl<'a> LiftedPlanes<'a> {
    /// An index over the cells of `lifted` on `grid`.
    pub fn new(lifted: &'a LiftedCells, grid: Grid) -> Self {
        LiftedPlanes { lifted, index: CellIndex::new(grid.res(), &lifted.keys) }
    }
}

impl Planes for LiftedPlanes<'_> {
    #[inline]
    fn plane(&self, cell: UVec3) -> Option<CellPlane> {
        self.index.find(&self.lifted.keys, cell).map(|i| self.lifted.plane(i))
    }
}

/// The vertex-consistent field of the lifted cells on `grid`, with cracks closed. It takes the
/// cells, so that the labels, which read the field alone, run after their memory is freed (a
/// fifth of a pivot-512 decode's peak).
pub fn vertex_field(lifted: LiftedCells, grid: Grid, opts: &FieldOptions) -> Field {
    let mut field = average_field(&lifted, grid, opts);
    let grow = |field: &mut Field, from: Option<&[usize]>| {
        let planes = LiftedPlanes::new(&lifted, grid);
        close_cracks(field, opts, from, |v| ring_value(&planes, grid, v, opts));
    };
    match opts.cracks {
        CrackRule::Off => {}
        CrackRule::Grow => grow(&mut field, None),
        CrackRule::FixSigns => {
            let touched = fix_crack_signs(&mut field);
            grow(&mut field, Some(&touched));
        }
        CrackRule::Label => {
            drop(lifted);
            label_field(&mut field, opts.close_holes);
        }
    }
    field
}

/// [`CrackRule::Label`] on a field of every covered cell: the values follow the labels of
/// [`label_fixes`] and the cells it grows are added.
fn label_field(field: &mut Field, close_holes: bool) {
    let grid = field.grid;
    let runs = CoveredRuns::from_cells(grid.res(), &field.cells);
    let labels =
        label_fixes(&runs, grid, close_holes, |v, _| field.vertex(v).map(|i| field.values[i]));
    for &(v, value) in &labels.fixes {
        if let Some(i) = field.vertex(unpack(v)) {
            field.values[i] = value;
        }
    }
    field.stats = FieldStats {
        fixed_vertices: labels.fixes.len(),
        grown_cells: labels.growth.cells.len(),
        regions: labels.regions,
        conflict_vertices: labels.conflict_vertices,
        ..field.stats
    };
    if !labels.growth.cells.is_empty() {
        let growth = Growth::from(labels.growth);
        *field = insert_cells(field, &growth.cells, |v| growth_value(&growth, v));
    }
}

/// The field of the lifted cells on `grid` before crack closing: per corner vertex, the mean
/// of the incident cells' plane values by [`FieldOptions::averaging`], snapped by
/// [`snap_zero`]. CPU twin of `shaders/average_field.wgsl`; one vertex is [`vertex_value`].
pub fn average_field(lifted: &LiftedCells, grid: Grid, opts: &FieldOptions) -> Field {
    let h = grid.h() as f32;
    let (vertices, vertex_index, cell_vertices, values) = corner_table(
        grid,
        &lifted.keys,
        |mean: &mut Mean, cell, corner| {
            mean.add(lifted.plane(cell).corner_value(corner, h), lifted.moved[cell]);
        },
        |_, mean| snap_zero(mean.get(opts.averaging).unwrap_or(0.0), h),
    );
    Field {
        grid,
        cells: lifted.keys.clone(),
        covered: vec![true; lifted.len()],
        cell_vertices,
        vertices,
        values,
        stats: FieldStats { covered_cells: lifted.len(), ..FieldStats::default() },
        vertex_index,
    }
}

/// The value [`average_field`] gives grid vertex `v`: the mean of the plane values of the
/// covered cells that have `v` as a corner, in corner order, snapped; `None` when no covered
/// cell touches `v`. `cells` is what the caller knows of which of them are covered
/// ([`Planes::corner_planes`]; [`ALL_CELLS`]: nothing).
pub fn vertex_value(
    planes: &impl Planes,
    grid: Grid,
    v: UVec3,
    averaging: Averaging,
    cells: u8,
) -> Option<f32> {
    let h = grid.h() as f32;
    let mut mean = Mean::default();
    for (corner, plane) in planes.corner_planes(v, grid.res(), cells).iter().enumerate() {
        if let Some(plane) = plane {
            mean.add(plane.corner_value(corner, h), plane.moved);
        }
    }
    mean.get(averaging).map(|x| snap_zero(x, h))
}

/// What crack closing reads of the field it grows.
pub trait CrackField: Sync {
    /// Whether `cell` is one of the field's cells before growth.
    fn is_meshed(&self, cell: UVec3) -> bool;
    /// The value of grid vertex `v` if it is a corner of one of the field's cells.
    fn vertex_value(&self, v: UVec3) -> Option<f32>;
}

/// A [`Field`] with an index over its cells, as crack closing reads it.
struct IndexedField<'a> {
    field: &'a Field,
    cell_index: CellIndex,
}

impl CrackField for IndexedField<'_> {
    fn is_meshed(&self, cell: UVec3) -> bool {
        self.cell_index.find(&self.field.cells, cell).is_some()
    }

    fn vertex_value(&self, v: UVec3) -> Option<f32> {
        self.field.vertex(v).map(|i| self.field.values[i])
    }
}

/// The cells that crack closing adds to a field, and the values of the vertices they bring.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Growth {
    /// Packed keys of the added cells, ascending.
    pub cells: Vec<u64>,
    /// The value of every corner of an added cell that no cell of the field had, by packed
    /// vertex key, ascending; snapped by [`snap_zero`].
    pub new_values: Vec<(u64, f32)>,
    /// Growth rounds that added cells.
    pub rounds: u32,
    /// Whether growth stopped at a bound with cracks left open.
    pub capped: bool,
    /// Cells that growth wanted but could not value.
    pub unvalued: usize,
}

impl From<Grown> for Growth {
    fn from(grown: Grown) -> Self {
        Growth { cells: grown.cells, new_values: grown.new_values, ..Growth::default() }
    }
}

// A fixed vertex must keep its sign through the snap of the values it is averaged with.
const _: () = assert!(FIXED_MAGNITUDE >= ZERO_SNAP);

/// Closes most cracks without leaving the covered cells. The surface lies inside the active
/// voxels, so an uncovered cell is wholly inside or wholly outside, and so is every grid vertex
/// it touches. A crack is a face between a covered cell and an uncovered cell `U` whose corners
/// disagree in sign; such cells `U` are grouped when they share a valued corner (they then lie
/// on the same side), each group takes the sign most of its valued corners have (each vote
/// saturates at [`VOTE_SATURATION`]` · h`), and every valued corner of the group that disagrees
/// gets that sign with magnitude [`FIXED_MAGNITUDE`]` · h` ([`crack_sign_fixes`]). One pass, from the averaged
/// values only: repeating it would let one wrong vote cascade along a thin part (measured on
/// ADIS16480 at 256), so what the pass creates or leaves is closed by [`close_cracks`].
///
/// Returns the covered cells that touch a changed vertex: the only places a crack can be left.
pub fn fix_crack_signs(field: &mut Field) -> Vec<usize> {
    let grid = field.grid;
    let indexed =
        IndexedField { field: &*field, cell_index: CellIndex::new(grid.res(), &field.cells) };
    // Only a cell whose corners change sign can have a sign-changing face.
    let frontier: Vec<(u64, [f32; 8])> = (0..field.cells.len())
        .into_par_iter()
        .map(|c| (field.cells[c], field.cell_vertices[c].map(|v| field.values[v as usize])))
        .filter(|(_, vals)| !matches!(crate::decode::cube::cell_case(*vals), 0 | 255))
        .collect();
    let cracked = crack_candidates(&frontier, grid, |n| indexed.is_meshed(n));
    let fixes = crack_sign_fixes(&cracked, &indexed, grid);
    let touched = fixed_cells(&fixes, &indexed);
    let cell_index = indexed.cell_index;
    for &(v, value) in &fixes {
        if let Some(i) = field.vertex(unpack(v)) {
            field.values[i] = value;
        }
    }
    field.stats.fixed_vertices += fixes.len();
    touched.iter().filter_map(|&c| cell_index.find(&field.cells, unpack(c))).collect()
}

/// The sign fixes of [`fix_crack_signs`] for the `cracked` cells (ascending keys: the unmeshed
/// cells across sign-changing faces of `field`'s cells, [`crack_candidates`]): the new value of
/// every fixed vertex, by packed key, in the order they are fixed.
pub fn crack_sign_fixes(cracked: &[u64], field: &impl CrackField, grid: Grid) -> Vec<(u64, f32)> {
    let h = grid.h() as f32;
    // Valued corners of each cracked cell, and groups of cells sharing one.
    let corners: Vec<Vec<(u64, f32)>> = cracked
        .iter()
        .map(|&k| {
            let idx = unpack(k);
            CORNER_OFFSETS
                .iter()
                .filter_map(|o| {
                    let v = idx + UVec3::from(o.map(u32::from));
                    field.vertex_value(v).map(|x| (pack(v), x))
                })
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
    let mut owner: FxHashMap<u64, usize> = FxHashMap::default();
    for (c, vs) in corners.iter().enumerate() {
        for &(v, _) in vs {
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
        let clamp = VOTE_SATURATION * h;
        votes[g] += vs.iter().map(|&(_, x)| f64::from(x.clamp(-clamp, clamp))).sum::<f64>();
    }
    let mut fixed: FxHashSet<u64> = FxHashSet::default();
    let mut fixes = Vec::new();
    for (c, vs) in corners.iter().enumerate() {
        let inside = votes[root(&mut group, c)] < 0.0;
        for &(v, x) in vs {
            if !fixed.contains(&v) && (x < 0.0) != inside {
                fixes.push((v, if inside { -FIXED_MAGNITUDE * h } else { FIXED_MAGNITUDE * h }));
                fixed.insert(v);
            }
        }
    }
    fixes
}

/// The meshed cells of `field` that have a vertex of `fixes` as a corner: ascending keys.
pub fn fixed_cells(fixes: &[(u64, f32)], field: &impl CrackField) -> Vec<u64> {
    let mut cells: Vec<u64> = fixes
        .iter()
        .flat_map(|&(v, _)| {
            let idx = unpack(v);
            CORNER_OFFSETS.iter().filter_map(move |o| {
                let o = UVec3::from(o.map(u32::from));
                if idx.cmplt(o).any() { None } else { Some(idx - o) }
            })
        })
        .filter(|&c| field.is_meshed(c))
        .map(pack)
        .collect();
    cells.sort_unstable();
    cells.dedup();
    cells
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
    let indexed =
        IndexedField { field: &*field, cell_index: CellIndex::new(grid.res(), &field.cells) };
    let corners_of =
        |c: usize| (field.cells[c], field.cell_vertices[c].map(|v| field.values[v as usize]));
    let frontier: Vec<(u64, [f32; 8])> = match from {
        Some(cells) => cells.iter().map(|&c| corners_of(c)).collect(),
        None => (0..field.cells.len()).into_par_iter().map(corners_of).collect(),
    };
    let first = crack_candidates(&frontier, grid, |n| indexed.is_meshed(n));
    let growth = grow_cracks(&indexed, grid, field.cells.len(), first, opts, new_value);
    field.stats.rounds = growth.rounds;
    field.stats.cracks_left = growth.capped;
    field.stats.grown_cells = growth.cells.len();
    field.stats.unvalued_cells = growth.unvalued;
    if growth.cells.is_empty() {
        return;
    }

    *field = insert_cells(field, &growth.cells, |v| growth_value(&growth, v));
}

/// `field` with the uncovered cells `extra` (ascending keys, none of them in `field`) added;
/// the vertices they bring are valued by `value`, the others keep theirs. Linear merges of the sorted cells and vertices, `O(C + V)`, without the corner
/// table's 8-way merge.
fn insert_cells(field: &Field, extra: &[u64], value: impl Fn(u64) -> f32) -> Field {
    let grid = field.grid;
    let corner_keys =
        |k: u64| CORNER_OFFSETS.map(|o| pack(unpack(k) + UVec3::from(o.map(u32::from))));
    let mut added: Vec<u64> = extra
        .iter()
        .flat_map(|&k| corner_keys(k))
        .filter(|&v| field.vertex(unpack(v)).is_none())
        .collect();
    added.sort_unstable();
    added.dedup();
    let total = field.vertices.len() + added.len();
    let mut vertices = Vec::with_capacity(total);
    let mut values = Vec::with_capacity(total);
    let mut new_index = Vec::with_capacity(field.vertices.len());
    let mut next = added.iter().peekable();
    for (&key, &x) in field.vertices.iter().zip(&field.values) {
        while let Some(&a) = next.next_if(|&&a| a < key) {
            vertices.push(a);
            values.push(value(a));
        }
        new_index.push(vertices.len() as u32);
        vertices.push(key);
        values.push(x);
    }
    for &a in next {
        vertices.push(a);
        values.push(value(a));
    }
    let vertex_index = CellIndex::new(grid.res() + 1, &vertices);
    let corners_of = |k: u64| {
        corner_keys(k).map(|v| vertex_index.find(&vertices, unpack(v)).map_or(0, |i| i as u32))
    };
    let n = field.cells.len() + extra.len();
    let mut cells = Vec::with_capacity(n);
    let mut cell_covered = Vec::with_capacity(n);
    let mut cell_vertices = Vec::with_capacity(n);
    let mut next = extra.iter().peekable();
    for (c, &key) in field.cells.iter().enumerate() {
        while let Some(&k) = next.next_if(|&&k| k < key) {
            cells.push(k);
            cell_covered.push(false);
            cell_vertices.push(corners_of(k));
        }
        cells.push(key);
        cell_covered.push(field.covered[c]);
        cell_vertices.push(field.cell_vertices[c].map(|v| new_index[v as usize]));
    }
    for &k in next {
        cells.push(k);
        cell_covered.push(false);
        cell_vertices.push(corners_of(k));
    }
    Field {
        grid,
        cells,
        covered: cell_covered,
        cell_vertices,
        vertices,
        values,
        stats: field.stats,
        vertex_index,
    }
}

/// What [`crate::decode::crossing::crossing_cells`] finds: the input of [`crossing_field`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Crossing {
    /// The covered decode cells whose corners change sign in the averaged field
    /// ([`crate::decode::cube::cell_case`] neither 0 nor 255), ascending keys, each with its 8 corner
    /// values ([`CORNER_OFFSETS`] order): the values [`crate::decode::field::average_field`] gives over
    /// every lifted cell.
    pub cells: Vec<(u64, [f32; 8])>,
    /// The uncovered cells across their sign-changing faces, ascending keys: where cracks can
    /// open ([`crate::decode::field::crack_candidates`] of `cells`).
    pub cracked: Vec<u64>,
    /// Every covered cell, as runs: what [`CrackRule::Label`] reads.
    pub covered: CoveredRuns,
}

/// The field that [`vertex_field`] gives over every lifted cell, made from only the covered
/// cells whose corners change sign and the uncovered cells across their sign-changing faces
/// (`crossing`, [`crate::decode::crossing::crossing_cells`]), while `rest` finds the plane of every
/// covered cell, of `covered_cells` in all. Crack closing runs before the field is made,
/// reading every covered cell through `rest`; the field then holds the crossing cells, the
/// covered cells that the sign fixes make change sign and the grown cells. The covered cells
/// it leaves out have corners of one sign, where marching cubes makes nothing, so the mesh is
/// the same.
pub fn crossing_field(
    crossing: Crossing,
    rest: &impl Planes,
    covered_cells: usize,
    grid: Grid,
    opts: &FieldOptions,
) -> Field {
    let Crossing { cells: mut crossing, cracked, covered: covered_runs } = crossing;
    let mut stats = FieldStats { covered_cells, ..FieldStats::default() };
    let mut grown = Vec::new();
    if opts.cracks != CrackRule::Off {
        let mut covered = CoveredCells { rest, grid, averaging: opts.averaging, fixed: None };
        let mut fixes = Vec::new();
        // The fixes, the covered cells they touch (with their new corner values), the growth.
        let mut labelled = None;
        let (from, growth) = match opts.cracks {
            CrackRule::Label => {
                // Before any fix: the averaged values, read from the cells the sweep says are
                // covered.
                let labels = label_fixes(&covered_runs, grid, opts.close_holes, |v, cells| {
                    vertex_value(rest, grid, v, opts.averaging, cells)
                });
                fixes = labels.fixes;
                labelled = Some((labels.regions, labels.conflict_vertices));
                (fixed_frontier(&fixes, &mut covered), Growth::from(labels.growth))
            }
            CrackRule::FixSigns => {
                fixes = crack_sign_fixes(&cracked, &covered, grid);
                let from = fixed_frontier(&fixes, &mut covered);
                let first = crack_candidates(&from, grid, |n| covered.is_meshed(n));
                let ring = |v| ring_value(rest, grid, v, opts);
                (from, grow_cracks(&covered, grid, covered_cells, first, opts, ring))
            }
            _ => {
                let ring = |v| ring_value(rest, grid, v, opts);
                (Vec::new(), grow_cracks(&covered, grid, covered_cells, cracked, opts, ring))
            }
        };
        let (regions, conflict_vertices) = labelled.unwrap_or_default();
        stats = FieldStats {
            fixed_vertices: fixes.len(),
            rounds: growth.rounds,
            cracks_left: growth.capped,
            grown_cells: growth.cells.len(),
            unvalued_cells: growth.unvalued,
            regions,
            conflict_vertices,
            ..stats
        };
        // The fixes in the crossing cells' corners, then the cells they make change sign.
        let in_crossing = |c: u64| crossing.binary_search_by_key(&c, |x| x.0).ok();
        let fixed_corners: Vec<(usize, usize, f32)> = fixes
            .par_iter()
            .flat_map_iter(|&(v, value)| {
                let v = unpack(v);
                CORNER_OFFSETS.iter().enumerate().filter_map(move |(corner, o)| {
                    let o = UVec3::from(o.map(u32::from));
                    if v.cmplt(o).any() {
                        return None;
                    }
                    Some((in_crossing(pack(v - o))?, corner, value))
                })
            })
            .collect();
        let mut added: Vec<(u64, [f32; 8])> = from
            .into_par_iter()
            .filter(|(c, values)| {
                !matches!(crate::decode::cube::cell_case(*values), 0 | 255)
                    && in_crossing(*c).is_none()
            })
            .collect();
        for (i, corner, value) in fixed_corners {
            crossing[i].1[corner] = value;
        }
        grown = growth
            .cells
            .iter()
            .map(|&c| {
                let idx = unpack(c);
                let values = CORNER_OFFSETS.map(|o| {
                    let v = idx + UVec3::from(o.map(u32::from));
                    covered.vertex_value(v).unwrap_or_else(|| growth_value(&growth, pack(v)))
                });
                (c, values)
            })
            .collect();
        if !(added.is_empty() && grown.is_empty()) {
            added.extend_from_slice(&grown);
            added.sort_unstable_by_key(|c| c.0);
            merge_into(&mut crossing, &added);
        }
    }
    let keys: Vec<u64> = crossing.iter().map(|c| c.0).collect();
    let (vertices, vertex_index, cell_vertices, values) = corner_table(
        grid,
        &keys,
        |value: &mut Option<f32>, cell, corner| {
            value.get_or_insert(crossing[cell].1[corner]);
        },
        |_, value| value.unwrap_or(0.0),
    );
    let covered = keys.iter().map(|c| grown.binary_search_by_key(c, |g| g.0).is_err()).collect();
    Field { grid, cells: keys, covered, cell_vertices, vertices, values, stats, vertex_index }
}

/// Sets the `fixes` in `covered` and returns the covered cells that touch a fixed vertex, with
/// their corner values after the fixes.
fn fixed_frontier<P: Planes>(
    fixes: &[(u64, f32)],
    covered: &mut CoveredCells<'_, P>,
) -> Vec<(u64, [f32; 8])> {
    let touched = fixed_cells(fixes, &*covered);
    covered.fixed = Some(fixes.iter().copied().collect());
    let covered = &*covered;
    touched.par_iter().map(|&c| (c, corner_values(covered, c))).collect()
}

/// Merges `b` into `a`, each ascending by key, in place: from the back, so that only the
/// items after `b`'s first one move.
fn merge_into<T: Copy + Default>(a: &mut Vec<(u64, T)>, b: &[(u64, T)]) {
    let mut i = a.len();
    a.resize(a.len() + b.len(), (0, T::default()));
    let mut j = b.len();
    let mut out = a.len();
    while j > 0 {
        out -= 1;
        if i > 0 && a[i - 1].0 > b[j - 1].0 {
            i -= 1;
            a[out] = a[i];
        } else {
            j -= 1;
            a[out] = b[j];
        }
    }
}

/// The values of the 8 corners of cell `cell` in `field` (0 where it has none).
pub fn corner_values(field: &impl CrackField, cell: u64) -> [f32; 8] {
    let idx = unpack(cell);
    CORNER_OFFSETS.map(|o| field.vertex_value(idx + UVec3::from(o.map(u32::from))).unwrap_or(0.0))
}

/// Every covered cell, as crack closing reads it when the field holds only some of them:
/// planes through `rest`, vertex values as [`vertex_value`] gives them, or the sign fixes once
/// made (`fixed`, by vertex key).
struct CoveredCells<'a, P: Planes> {
    rest: &'a P,
    grid: Grid,
    averaging: Averaging,
    fixed: Option<FxHashMap<u64, f32>>,
}

impl<P: Planes> CrackField for CoveredCells<'_, P> {
    fn is_meshed(&self, cell: UVec3) -> bool {
        self.rest.covers(cell)
    }

    fn vertex_value(&self, v: UVec3) -> Option<f32> {
        match self.fixed.as_ref().and_then(|f| f.get(&pack(v))) {
            Some(&x) => Some(x),
            None => vertex_value(self.rest, self.grid, v, self.averaging, ALL_CELLS),
        }
    }
}

/// The value `growth` gives vertex key `v` (0 where it gives none: every corner of an added
/// cell has one).
#[inline]
pub fn growth_value(growth: &Growth, v: u64) -> f32 {
    growth.new_values.binary_search_by_key(&v, |e| e.0).map_or(0.0, |i| growth.new_values[i].1)
}

/// The unmeshed cells across the sign-changing faces of the `frontier` cells (key and the 8
/// corner values): sorted, unique. A face changes sign when some but not all of its 4 corners
/// are negative. CPU twin of `shaders/crack_candidates.wgsl`.
pub fn crack_candidates(
    frontier: &[(u64, [f32; 8])],
    grid: Grid,
    is_meshed: impl Fn(UVec3) -> bool + Sync,
) -> Vec<u64> {
    let res = grid.res() as i32;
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
        .filter(|&n| !is_meshed(n))
        .map(pack)
        .collect();
    candidates.par_sort_unstable();
    candidates.dedup();
    candidates
}

/// Crack closing's growth rounds (module docs) from the first round's candidates `first`
/// ([`crack_candidates`] of the cells to start from), for a field of `meshed_cells` cells.
/// `new_value` values vertices that no meshed cell touches.
pub fn grow_cracks(
    field: &impl CrackField,
    grid: Grid,
    meshed_cells: usize,
    first: Vec<u64>,
    opts: &FieldOptions,
    new_value: impl Fn(UVec3) -> Option<f32> + Sync,
) -> Growth {
    let cap = ((meshed_cells as f64 * opts.max_grown_fraction) as usize).max(1024);
    let mut grown: FxHashSet<u64> = FxHashSet::default();
    let mut new_values: FxHashMap<u64, f32> = FxHashMap::default();
    let mut unvalued: FxHashSet<u64> = FxHashSet::default();
    let mut growth = Growth::default();
    let mut candidates = first;
    loop {
        candidates.retain(|k| !grown.contains(k) && !unvalued.contains(k));
        if candidates.is_empty() {
            break;
        }
        if growth.rounds >= opts.max_rounds || grown.len() + candidates.len() > cap {
            growth.capped = true;
            break;
        }
        // Values of the new corners first (in parallel), then the cells that can be valued.
        let mut missing: Vec<u64> = candidates
            .iter()
            .flat_map(|&k| {
                let idx = unpack(k);
                CORNER_OFFSETS.map(|o| pack(idx + UVec3::from(o.map(u32::from))))
            })
            .filter(|v| field.vertex_value(unpack(*v)).is_none() && !new_values.contains_key(v))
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
        for &k in &candidates {
            let idx = unpack(k);
            let corners = CORNER_OFFSETS.map(|o| pack(idx + UVec3::from(o.map(u32::from))));
            if corners.iter().any(|v| no_value.contains(v)) {
                unvalued.insert(k);
                continue;
            }
            let vals = corners.map(|v| match field.vertex_value(unpack(v)) {
                Some(x) => x,
                None => new_values.get(&v).copied().unwrap_or(0.0),
            });
            grown.insert(k);
            next.push((k, vals));
        }
        growth.rounds += 1;
        candidates = crack_candidates(&next, grid, |n| field.is_meshed(n));
    }
    growth.cells = grown.into_iter().collect();
    growth.cells.sort_unstable();
    growth.new_values = new_values.into_iter().collect();
    growth.new_values.sort_unstable_by_key(|e| e.0);
    growth.unvalued = unvalued.len();
    growth
}

/// The mean plane value at vertex `v` of the covered cells in the nearest non-empty ring
/// around it; ring `k` is the shell of cells at Chebyshev distance `k` from the 8 cells that
/// touch `v`.
pub fn ring_value(planes: &impl Planes, grid: Grid, v: UVec3, opts: &FieldOptions) -> Option<f32> {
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
                    if let Some(plane) = planes.plane(c.as_uvec3()) {
                        mean.add(plane.value_at(&grid, c.as_uvec3(), v.as_uvec3()), plane.moved);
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

#[cfg(test)]
mod tests {
    use glam::Vec3;

    use super::*;

    /// The cells of a 16-grid within a voxel of a sphere, with the sphere's tangent planes and
    /// every third plane marked moved.
    fn sphere_cells(grid: Grid) -> LiftedCells {
        let (center, radius) = (Vec3::splat(0.03), 0.31);
        let mut lifted = LiftedCells::default();
        let r = grid.res();
        for i in 0..r {
            for j in 0..r {
                for k in 0..r {
                    let idx = UVec3::new(i, j, k);
                    let c = grid.cell_center(idx).as_vec3();
                    let d = (c - center).length() - radius;
                    if d.abs() > grid.h() as f32 {
                        continue;
                    }
                    lifted.keys.push(pack(idx));
                    lifted.normals.push((c - center).normalize());
                    lifted.center_values.push(d);
                    lifted.moved.push(lifted.keys.len() % 3 == 0);
                }
            }
        }
        lifted
    }

    #[test]
    fn the_corner_table_lists_every_corner_once_and_points_each_cell_at_its_corners() {
        // 16 slabs in up to 64 chunks: every slab starts a chunk, so every chunk border is
        // crossed by cells.
        for res in [16, 64] {
            let grid = Grid::new(res).expect("grid");
            let lifted = sphere_cells(grid);
            let field = average_field(&lifted, grid, &FieldOptions::default());
            let mut expected: Vec<u64> = lifted
                .keys
                .iter()
                .flat_map(|&k| {
                    CORNER_OFFSETS.map(|o| pack(unpack(k) + UVec3::from(o.map(u32::from))))
                })
                .collect();
            expected.sort_unstable();
            expected.dedup();
            assert_eq!(field.vertices, expected);
            for (c, corners) in field.cell_vertices.iter().enumerate() {
                for (d, &v) in corners.iter().enumerate() {
                    let o = UVec3::from(CORNER_OFFSETS[d].map(u32::from));
                    assert_eq!(field.vertices[v as usize], pack(unpack(lifted.keys[c]) + o));
                }
            }
        }
    }

    #[test]
    fn vertex_value_is_the_value_average_field_gives() {
        let grid = Grid::new(16).expect("grid");
        let lifted = sphere_cells(grid);
        let planes = LiftedPlanes::new(&lifted, grid);
        for averaging in [Averaging::Plain, Averaging::PreferUnmoved] {
            let opts = FieldOptions { averaging, ..FieldOptions::default() };
            let field = average_field(&lifted, grid, &opts);
            assert!(field.vertices.len() > 500);
            for (&v, &value) in field.vertices.iter().zip(&field.values) {
                assert_eq!(
                    vertex_value(&planes, grid, unpack(v), averaging, ALL_CELLS),
                    Some(value)
                );
            }
            let outside = UVec3::new(8, 8, 8);
            assert!(field.vertex(outside).is_none());
            assert_eq!(vertex_value(&planes, grid, outside, averaging, ALL_CELLS), None);
        }
    }
}
