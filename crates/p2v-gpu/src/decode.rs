//! The GPU decoder: tokens → watertight mesh, the stages of `p2v_core::decode::decode_with` with
//! lifting, the field and marching cubes on the device and the mesh equal to the CPU's.
//!
//! ```text
//! upload → lift_tokens (+ host re-check of uncertain tokens) → per slab:
//!   phase 1: lift_cells → average_field (+ host values of uncertain vertices) → crack_candidates
//! → labels on the host (the border of the covered cells): value fixes, cells at conflicts
//! → per slab, phase 2: lift_cells (+ grown cells) → average_field → mc_classify → mc_emit
//!   → mc_vertices → read back → weld slabs → input frame
//! ```
//!
//! **Slabs.** The grid is cut into ranges of x-planes whose buffers each fit one storage
//! binding of the adapter (128 MiB on lavapipe): a slab holds one plane of cells more on each
//! side than it owns, so its vertex values and crack candidates are those of the whole grid,
//! and slabs weld on the host by grid-edge id. Small inputs are one slab. A slab that turns out
//! too big once counted is split in two.
//!
//! **Equality with the CPU.** Integer work (cell keys, sorting, welding) is exact. Float work is
//! `f32` here and partly `f64` on the CPU, so the few decisions that hinge on a threshold are
//! re-made on the host with the CPU's own functions whenever the device's number lies within a
//! margin of the threshold ([`TOKEN_MARGIN`], [`VALUE_MARGIN_ULPS`]): the voxel of a pivot,
//! moved or not, and the snap of a vertex value (the only thing that decides a sign). So cells,
//! signs, connectivity and vertex order equal the CPU's; positions differ by `f32` rounding.
//!
//! **Crack closing** runs on the host with the CPU's functions, by `FieldOptions::cracks`. With
//! the default `CrackRule::Label` the host labels the grid from the covered cells read back
//! from the device (`label::label_fixes` over their runs, the field at the border of the
//! covered cells from the CPU planes of their tokens): the same labels, fixes and grown cells
//! as the CPU, so the mesh is closed by the same argument (`p2v_core::decode::label`), and no
//! step deletes triangles afterwards. With `FixSigns` and `Grow` the unmeshed cells across
//! sign-changing faces come from the device (every cell), and the host makes the one
//! sign-fixing pass (`field::crack_sign_fixes`) and grows (`field::grow_cracks`). The fixed
//! and the grown vertex values go to phase 2 in the host table, which `average_field.wgsl`
//! prefers over its own mean.

use std::ops::Range;

use p2v_core::decode::cube::{EDGE_AXIS, EDGE_CORNERS, flat_table};
use p2v_core::decode::field::{
    Averaging, CrackField, CrackRule, FieldStats, Growth, ZERO_SNAP, crack_candidates,
    crack_sign_fixes, fixed_cells, grow_cracks, ring_value,
};
use p2v_core::decode::label::{CoveredRuns, label_fixes};
use p2v_core::decode::lift::{check_levels, lift};
use p2v_core::geom::grid::{Grid, pack};
use p2v_core::glam::Vec3;
use p2v_core::{DecodeOptions, Decoded, Stages};
use p2v_core::{Error, ErrorKind, Result, TokenSet, TriMesh};

use crate::device::{Bind, Gpu};
use crate::host::{FixedCells, HostCells, exact_vertex_values, frontier, key_of, token_record};
use crate::shaders::{
    GpuLevel, GpuToken, GpuTokenPlane, INFO_TOKEN, PLANE_VALID, Params, Stage, UNCERTAIN_WORDS,
};

/// Per-token decisions closer than this fraction of the level's `h` to their threshold are
/// re-made on the host. The device's offsets are exact to about `1e-7 h` (module docs of
/// `shaders/lift_tokens.wgsl`), so this leaves a factor of 100; the encoder keeps every pivot
/// `1e-3 h` inside its voxel, so the voxel decision of its tokens is never re-made.
pub const TOKEN_MARGIN: f32 = 1e-5;

/// Vertex values whose magnitude lies within this many `f32` epsilons of `(factor + 1) · h`
/// of the snap threshold are re-made on the host. A value is the mean of at most 8 plane
/// values of magnitude up to `(factor + 1) h`, each a sum of a few `f32` roundings of a
/// normal and a distance that differ from the CPU's by a few ulps; 64 ulps of that scale
/// leave a wide margin over the differences measured (see the parity tests).
pub const VALUE_MARGIN_ULPS: f32 = 64.0;

/// Capacity of an append list before its first use; lists grow when they overflow.
const FIRST_LIST_CAPACITY: u32 = 4096;

/// What the GPU decoder did besides what [`Decoded`] says.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct GpuStats {
    /// Slabs of x-planes the grid was cut into for the last pass (1: it fit whole).
    pub slabs: usize,
    /// Tokens whose plane the host re-made with the CPU function.
    pub tokens_rechecked: usize,
    /// Vertices whose value the host re-made with the CPU function.
    pub vertices_rechecked: usize,
}

/// Decodes `tokens` on `gpu`; the same result as [`p2v_core::decode::decode_with`] (module docs).
pub fn decode(
    gpu: &Gpu,
    tokens: &TokenSet,
    opts: &DecodeOptions,
    stages: &mut Stages<'_>,
) -> Result<(Decoded, GpuStats)> {
    tokens.validate()?;
    let res = opts.res.unwrap_or(tokens.meta.r_max);
    let grid = Grid::new(res)?;
    check_levels(tokens, grid)?;
    let mut stats = GpuStats::default();
    let up = stages.run("upload", || Uploaded::new(gpu, tokens, grid))?;
    let (plane_cells, degenerate_tokens) = stages.run("lift", || {
        let (rechecked, degenerate) = up.lift_tokens(gpu, tokens)?;
        stats.tokens_rechecked = rechecked;
        Ok::<_, Error>((up.count_planes(gpu)?, degenerate))
    })?;
    let covered_cells: u64 = plane_cells.iter().map(|&c| u64::from(c)).sum();
    if covered_cells == 0 {
        return Err(Error::token("the token file has no usable tokens"));
    }
    let d = Decoder { gpu, tokens, grid, up: &up, opts, plane_cells };

    // Phase 1: the field of the covered cells, its uncertain values, crack candidates.
    let mut table = HostTable::default();
    let mut keys = Vec::with_capacity(covered_cells as usize);
    let mut infos = Vec::with_capacity(covered_cells as usize);
    let mut candidates = Vec::new();
    let mut kept: Option<(Slab, SlabCells, SlabField)> = None;
    let mut slabs = d.plan();
    while let Some(slab) = slabs.pop() {
        let Fit::Done(cells) = stages.run("lift", || d.lift_slab(&slab, &[]))? else {
            slabs.extend(slab.split()?.into_iter().rev());
            continue;
        };
        let field = stages.run("field", || -> Result<_> {
            let Fit::Done(field) = d.field_slab(&slab, &cells, &mut table, &mut stats, false)?
            else {
                return Ok(None);
            };
            if matches!(opts.field.cracks, CrackRule::Grow | CrackRule::FixSigns) {
                candidates.extend(d.candidates_slab(&slab, &cells, &field)?);
            }
            if opts.field.cracks != CrackRule::Off {
                let own = cells.own.clone();
                keys.extend(read_u64(gpu, &cells.key, own.clone())?);
                infos.extend(read_u32(gpu, &cells.info, own)?);
            }
            Ok(Some(field))
        })?;
        let Some(field) = field else {
            slabs.extend(slab.split()?.into_iter().rev());
            continue;
        };
        // The whole grid in one slab: phase 2 starts from here unless crack closing grows it.
        if slab.own == (0..res) {
            kept = Some((slab, cells, field));
        }
    }

    // Crack closing on the host: the labels, or the sign fixes and the growth rounds.
    let mut labelled = (0, 0);
    let (fixes, growth) = stages.run("crack closing", || -> (Vec<(u64, f32)>, Growth) {
        candidates.sort_unstable();
        candidates.dedup();
        let runs = match opts.field.cracks {
            CrackRule::Label => Some(CoveredRuns::from_cells(res, &keys)),
            _ => None,
        };
        let host = HostCells::new(tokens, grid, opts.field.averaging, keys, infos);
        let cells = host.len();
        let ring = |v| ring_value(&host, grid, v, &opts.field);
        match (opts.field.cracks, runs) {
            (CrackRule::Label, Some(runs)) => {
                let close = opts.field.close_holes;
                let labels = label_fixes(&runs, grid, close, |v, _| host.vertex_value(v));
                labelled = (labels.regions, labels.conflict_vertices);
                (labels.fixes, Growth::from(labels.growth))
            }
            (CrackRule::Grow, _) => {
                (Vec::new(), grow_cracks(&host, grid, cells, candidates, &opts.field, ring))
            }
            (CrackRule::FixSigns, _) => {
                let fixes = crack_sign_fixes(&candidates, &host, grid);
                let fixed = FixedCells::new(&host, &fixes);
                let from = frontier(&fixed_cells(&fixes, &fixed), &fixed);
                let first = crack_candidates(&from, grid, |n| fixed.is_meshed(n));
                let growth = grow_cracks(&fixed, grid, cells, first, &opts.field, ring);
                (fixes, growth)
            }
            _ => (Vec::new(), Growth::default()),
        }
    });
    table.add(&fixes);
    table.add(&growth.new_values);

    // Phase 2: the field of the covered and grown cells, marching cubes.
    let mut meshes = Vec::new();
    let mut slabs = d.plan();
    while let Some(slab) = slabs.pop() {
        let unchanged = growth.cells.is_empty() && fixes.is_empty();
        let reuse = kept.take().filter(|k| unchanged && k.0.own == slab.own);
        let fitted = match reuse {
            Some((_, cells, field)) => Some((cells, field)),
            None => stages.run("crack closing", || -> Result<_> {
                let grown = grown_in(&growth.cells, slab.held.clone());
                let Fit::Done(cells) = d.lift_slab(&slab, grown)? else { return Ok(None) };
                let Fit::Done(field) =
                    d.field_slab(&slab, &cells, &mut table, &mut stats, false)?
                else {
                    return Ok(None);
                };
                Ok(Some((cells, field)))
            })?,
        };
        let mesh = match fitted {
            Some((cells, field)) => {
                stages.run("marching cubes", || d.mc_slab(&slab, &cells, &field, slabs.len()))?
            }
            None => Fit::TooBig,
        };
        match mesh {
            Fit::Done(mesh) => meshes.push(mesh),
            Fit::TooBig => slabs.extend(slab.split()?.into_iter().rev()),
        }
    }
    stats.slabs = meshes.len();
    let unit = stages.run("marching cubes", || weld(meshes));
    if unit.triangles.is_empty() {
        return Err(Error::token("the tokens decode to an empty surface"));
    }
    let mesh = if opts.normalized {
        unit
    } else {
        stages.run("input frame", || tokens.meta.normalization.unapply(&unit))
    };
    let field = FieldStats {
        covered_cells: covered_cells as usize,
        grown_cells: growth.cells.len(),
        rounds: growth.rounds,
        cracks_left: growth.capped,
        fixed_vertices: fixes.len(),
        unvalued_cells: growth.unvalued,
        regions: labelled.0,
        conflict_vertices: labelled.1,
    };
    Ok((Decoded { mesh, res, field, degenerate_tokens }, stats))
}

/// The token planes as the device computes them, uncertain ones flagged and not re-made: for
/// the parity tests of `shaders/lift_tokens.wgsl` against `p2v_core::decode::lift::lift_tokens`.
pub fn device_token_planes(gpu: &Gpu, tokens: &TokenSet, grid: Grid) -> Result<Vec<GpuTokenPlane>> {
    tokens.validate()?;
    check_levels(tokens, grid)?;
    let up = Uploaded::new(gpu, tokens, grid)?;
    up.run_lift_tokens(gpu, tokens)?;
    let bytes = gpu.read(&up.planes, 0, u64::from(up.count) * PLANE_BYTES)?;
    Ok(bytemuck::pod_collect_to_vec(&bytes))
}

/// The field of the covered cells as the device computes it (vertex keys ascending, values),
/// before crack closing and before the host re-makes the uncertain values: for the parity
/// tests of `shaders/average_field.wgsl` against `p2v_core::decode::field::average_field`. The whole
/// grid must fit one slab.
pub fn device_field(
    gpu: &Gpu,
    tokens: &TokenSet,
    opts: &DecodeOptions,
) -> Result<(Vec<u64>, Vec<f32>)> {
    tokens.validate()?;
    let grid = Grid::new(opts.res.unwrap_or(tokens.meta.r_max))?;
    check_levels(tokens, grid)?;
    let up = Uploaded::new(gpu, tokens, grid)?;
    up.lift_tokens(gpu, tokens)?;
    let plane_cells = up.count_planes(gpu)?;
    let d = Decoder { gpu, tokens, grid, up: &up, opts, plane_cells };
    let slab = Slab::new(0..grid.res(), grid.res());
    let too_big = || Error::new(ErrorKind::ResourceLimit, "the grid does not fit one slab");
    let Fit::Done(cells) = d.lift_slab(&slab, &[])? else { return Err(too_big()) };
    let mut stats = GpuStats::default();
    let Fit::Done(field) =
        d.field_slab(&slab, &cells, &mut HostTable::default(), &mut stats, true)?
    else {
        return Err(too_big());
    };
    Ok((
        read_u64(gpu, &field.key, 0..field.count)?,
        read_u32(gpu, &field.value, 0..field.count)?.into_iter().map(f32::from_bits).collect(),
    ))
}

/// A pass on a slab either fits its buffers in one binding each or asks to be split.
enum Fit<T> {
    Done(T),
    TooBig,
}

/// A range of x-planes of the decode grid (module docs).
#[derive(Debug, Clone, PartialEq, Eq)]
struct Slab {
    /// Cell planes owned.
    own: Range<u32>,
    /// Cell planes held: one more on each side, inside the grid.
    held: Range<u32>,
    /// Vertex planes.
    vertices: Range<u32>,
    /// The grid's resolution.
    res: u32,
}

impl Slab {
    fn new(own: Range<u32>, res: u32) -> Slab {
        let held = own.start.saturating_sub(1)..(own.end + 1).min(res);
        let vertices = own.start..own.end + 1;
        Slab { own, held, vertices, res }
    }

    /// The two halves of a slab, or a resource error when it is one plane already.
    fn split(&self) -> Result<[Slab; 2]> {
        if self.own.len() < 2 {
            return Err(Error::new(
                ErrorKind::ResourceLimit,
                format!(
                    "decode plane x = {} needs more than one storage binding of the adapter",
                    self.own.start
                ),
            ));
        }
        let mid = self.own.start + self.own.len() as u32 / 2;
        Ok([Slab::new(self.own.start..mid, self.res), Slab::new(mid..self.own.end, self.res)])
    }

    fn params(&self, grid: Grid) -> Params {
        let h = grid.h() as f32;
        Params {
            res: grid.res(),
            cell_x0: self.held.start,
            cell_x1: self.held.end,
            own_x0: self.own.start,
            own_x1: self.own.end,
            vertex_x0: self.vertices.start,
            vertex_x1: self.vertices.end,
            h,
            snap: ZERO_SNAP * h,
            ..Params::default()
        }
    }
}

/// What stays on the device for the whole decode: tokens, their planes and the tables.
struct Uploaded {
    count: u32,
    tokens: wgpu::Buffer,
    planes: wgpu::Buffer,
    levels: wgpu::Buffer,
    level_table: wgpu::Buffer,
    mc_table: wgpu::Buffer,
    /// Tokens per binding window (a multiple of 256).
    window: u32,
    max_factor: u32,
    grid: Grid,
}

/// Bytes of one token plane record.
const PLANE_BYTES: u64 = std::mem::size_of::<GpuTokenPlane>() as u64;
/// Bytes of one token.
const TOKEN_BYTES: u64 = std::mem::size_of::<GpuToken>() as u64;

impl Uploaded {
    fn new(gpu: &Gpu, tokens: &TokenSet, grid: Grid) -> Result<Uploaded> {
        // Cell info words keep 30 bits of token index.
        let count = u32::try_from(tokens.len())
            .ok()
            .filter(|&n| n <= INFO_TOKEN)
            .ok_or_else(|| Error::new(ErrorKind::ResourceLimit, "too many tokens for the GPU"))?;
        let gpu_tokens: Vec<GpuToken> = (0..tokens.len())
            .map(|t| GpuToken {
                pivot: tokens.pivots[t].to_array(),
                code: u32::from(tokens.signs[t] < 0) | (u32::from(tokens.levels[t]) << 8),
            })
            .collect();
        let mut levels = Vec::new();
        let mut table: Vec<[f32; 4]> = Vec::new();
        for &r in &tokens.meta.levels {
            let level = Grid::new(r)?;
            levels.push(GpuLevel {
                res: r,
                factor: grid.res() / r,
                h: level.h() as f32,
                table: table.len() as u32,
            });
            let split = |x: f64| {
                let hi = x as f32;
                [hi, (x - f64::from(hi)) as f32]
            };
            for i in 0..=r {
                let c = split(level.cell_center(p2v_core::glam::UVec3::splat(i)).x);
                let w = split(level.vertex_pos(p2v_core::glam::UVec3::splat(i)).x);
                table.push([c[0], c[1], w[0], w[1]]);
            }
        }
        let (offsets, edges) = flat_table();
        let mut mc: Vec<u32> = offsets.to_vec();
        mc.extend(edges.iter().map(|&e| u32::from(e)));
        mc.extend(EDGE_CORNERS.iter().map(|c| u32::from(c[0])));
        mc.extend(EDGE_AXIS.iter().map(|&a| u32::from(a)));
        let window = ((gpu.binding_limit() / PLANE_BYTES) as u32 / 256 * 256).max(256);
        Ok(Uploaded {
            count,
            tokens: gpu.upload("tokens", bytemuck::cast_slice(&gpu_tokens))?,
            planes: gpu.buffer("token planes", u64::from(count) * PLANE_BYTES)?,
            levels: gpu.upload("levels", bytemuck::cast_slice(&levels))?,
            level_table: gpu.upload("level table", bytemuck::cast_slice(&table))?,
            mc_table: gpu.upload("marching cubes table", bytemuck::cast_slice(&mc))?,
            window,
            max_factor: levels.iter().map(|l| l.factor).max().unwrap_or(1),
            grid,
        })
    }

    /// The binding windows over the tokens: (first token, tokens).
    fn windows(&self) -> impl Iterator<Item = (u32, u32)> + '_ {
        (0..self.count).step_by(self.window as usize).map(|w| (w, self.window.min(self.count - w)))
    }

    fn token_binds(&self, w: u32, n: u32) -> [Bind<'_>; 2] {
        [
            Bind::range(3, &self.tokens, u64::from(w) * TOKEN_BYTES, u64::from(n) * TOKEN_BYTES),
            Bind::range(4, &self.planes, u64::from(w) * PLANE_BYTES, u64::from(n) * PLANE_BYTES),
        ]
    }

    /// Every token's plane; the host re-makes the uncertain ones. Returns how many it
    /// re-made and how many tokens have no plane.
    fn lift_tokens(&self, gpu: &Gpu, tokens: &TokenSet) -> Result<(usize, usize)> {
        let mut uncertain = self.run_lift_tokens(gpu, tokens)?;
        uncertain.sort_unstable();
        uncertain.dedup();
        let mut degenerate = 0;
        for &t in &uncertain {
            let record = token_record(tokens, t as usize, self.grid);
            degenerate += usize::from(record.flags & PLANE_VALID == 0);
            let offset = u64::from(t) * PLANE_BYTES;
            gpu.queue.write_buffer(&self.planes, offset, bytemuck::bytes_of(&record));
        }
        Ok((uncertain.len(), degenerate))
    }

    /// Every token's plane on the device; returns the uncertain tokens.
    fn run_lift_tokens(&self, gpu: &Gpu, tokens: &TokenSet) -> Result<Vec<u32>> {
        let meta = &tokens.meta.pivot;
        let params = Params {
            token_margin: TOKEN_MARGIN,
            wall_eps: meta.wall_eps as f32,
            center_eps: meta.center_eps as f32,
            ..Params::default()
        };
        run_list(gpu, 1, 0, |encoder, list, capacity| {
            for (w, n) in self.windows() {
                let [tok, planes] = self.token_binds(w, n);
                let binds = [
                    Bind::whole(1, &self.levels),
                    Bind::whole(2, &self.level_table),
                    tok,
                    planes,
                    Bind::whole(5, list),
                ];
                let p = Params { base: w, capacity, ..params };
                gpu.dispatch(encoder, Stage::LiftTokens, "lift_tokens", p, n, &binds)?;
            }
            Ok(())
        })
    }

    /// Covered decode cells per decode x-plane.
    fn count_planes(&self, gpu: &Gpu) -> Result<Vec<u32>> {
        let res = self.grid.res();
        let counts = gpu.buffer("plane cells", u64::from(res) * 4)?;
        let mut encoder = gpu.encoder();
        for (w, n) in self.windows() {
            let [_, planes] = self.token_binds(w, n);
            let binds = [planes, Bind::whole(6, &counts)];
            let p = Params { base: w, ..Params::default() };
            gpu.dispatch(&mut encoder, Stage::LiftTokens, "count_planes", p, n, &binds)?;
        }
        gpu.finish(encoder)?;
        read_u32(gpu, &counts, 0..res)
    }
}

/// Runs `record` (which dispatches kernels appending `words`-word items to `list` with
/// `capacity`) until the list holds every item; returns the items. `expected` items make a
/// first capacity that rarely overflows.
fn run_list(
    gpu: &Gpu,
    words: u32,
    expected: u32,
    mut record: impl FnMut(&mut wgpu::CommandEncoder, &wgpu::Buffer, u32) -> Result<()>,
) -> Result<Vec<u32>> {
    let mut capacity = expected.max(FIRST_LIST_CAPACITY);
    loop {
        let list = gpu.buffer("list", 4 + u64::from(capacity) * u64::from(words) * 4)?;
        let mut encoder = gpu.encoder();
        record(&mut encoder, &list, capacity)?;
        gpu.finish(encoder)?;
        let count = gpu.read_words(&[(&list, 0)])?[0];
        if count <= capacity {
            let items = gpu.read(&list, 4, u64::from(count) * u64::from(words) * 4)?;
            return Ok(bytemuck::pod_collect_to_vec(&items));
        }
        capacity = count;
    }
}

/// Vertex values from the host, by vertex key, which `average_field.wgsl` takes in place of
/// its own: exact values of uncertain vertices, crack closing's sign fixes (added later, so
/// they win) and the values of grown vertices.
#[derive(Default)]
struct HostTable {
    entries: std::collections::BTreeMap<u64, f32>,
}

impl HostTable {
    fn add(&mut self, values: &[(u64, f32)]) {
        self.entries.extend(values.iter().copied());
    }
}

/// The sorted cells of a slab.
struct SlabCells {
    rows: wgpu::Buffer,
    key: wgpu::Buffer,
    info: wgpu::Buffer,
    plane: wgpu::Buffer,
    /// Indices of the cells the slab owns.
    own: Range<u32>,
    /// Cells held.
    count: u32,
}

/// The field of a slab.
struct SlabField {
    rows: wgpu::Buffer,
    key: wgpu::Buffer,
    value: wgpu::Buffer,
    /// The vertex of every corner of every owned cell (8 per held cell).
    corners: wgpu::Buffer,
    count: u32,
}

/// One slab's piece of the mesh, with what welding needs.
struct SlabMesh {
    positions: Vec<Vec3>,
    /// Slab edge id `3 · v + axis` of every vertex, ascending.
    edges: Vec<u32>,
    triangles: Vec<[u32; 3]>,
    /// Vertex keys of the slab's first vertex plane (slab vertices `0..len`).
    first_plane: Vec<u64>,
    /// First slab vertex of the last vertex plane, and the keys from there on.
    last_plane: (u32, Vec<u64>),
}

struct Decoder<'a> {
    gpu: &'a Gpu,
    tokens: &'a TokenSet,
    grid: Grid,
    up: &'a Uploaded,
    opts: &'a DecodeOptions,
    plane_cells: Vec<u32>,
}

/// Bytes per held cell of the biggest buffer that grows with the cells: the triangles, at 4
/// per cell (a surface has about 2) of 12 bytes; the cell corners take 32. The planner's
/// budget; a slab that exceeds a binding once counted is split.
const PLAN_BYTES_PER_CELL: u64 = 48;

impl Decoder<'_> {
    /// Slabs in reverse order (the last is processed first by `pop`) whose held cells fit the
    /// binding budget.
    fn plan(&self) -> Vec<Slab> {
        let res = self.grid.res();
        let budget = self.gpu.binding_limit() / PLAN_BYTES_PER_CELL;
        let cells = |r: &Range<u32>| -> u64 {
            self.plane_cells[r.start as usize..r.end as usize].iter().map(|&c| u64::from(c)).sum()
        };
        let mut slabs = Vec::new();
        let mut x0 = 0;
        while x0 < res {
            let mut x1 = x0 + 1;
            while x1 < res && cells(&Slab::new(x0..x1 + 1, res).held) <= budget {
                x1 += 1;
            }
            slabs.push(Slab::new(x0..x1, res));
            x0 = x1;
        }
        slabs.reverse();
        slabs
    }

    fn fits(&self, bytes: u64) -> bool {
        bytes <= self.gpu.binding_limit()
    }

    /// The sorted cells of `slab`: the tokens' cells and the `extra` keys (grown cells).
    fn lift_slab(&self, slab: &Slab, extra: &[u64]) -> Result<Fit<SlabCells>> {
        let gpu = self.gpu;
        let res = self.grid.res();
        let params = slab.params(self.grid);
        let rows_count = slab.held.len() as u32 * res;
        let rows = gpu.buffer("cell rows", u64::from(rows_count + 1) * 4)?;
        let extra_buf = gpu.upload("grown cells", bytemuck::cast_slice(extra))?;
        let extra_n = extra.len() as u32;
        let mut encoder = gpu.encoder();
        for (w, n) in self.up.windows() {
            let [_, planes] = self.up.token_binds(w, n);
            let p = Params { base: w, ..params };
            let binds = [Bind { slot: 1, ..planes }, Bind::whole(3, &rows)];
            gpu.dispatch(&mut encoder, Stage::LiftCells, "count_cells", p, n, &binds)?;
        }
        let binds = [Bind::whole(2, &extra_buf), Bind::whole(3, &rows)];
        gpu.dispatch(&mut encoder, Stage::LiftCells, "count_extra", params, extra_n, &binds)?;
        gpu.exclusive_scan(&mut encoder, &rows, rows_count + 1)?;
        gpu.finish(encoder)?;
        let own_first = (slab.own.start - slab.held.start) * res;
        let own_end = (slab.own.end - slab.held.start) * res;
        let words = gpu.read_words(&[
            (&rows, u64::from(rows_count)),
            (&rows, u64::from(own_first)),
            (&rows, u64::from(own_end)),
        ])?;
        let (count, own) = (words[0], words[1]..words[2]);
        // The biggest per-cell buffer: 8 corner vertices (average_field.wgsl).
        if !self.fits(u64::from(count) * 32) {
            return Ok(Fit::TooBig);
        }
        let cursor = gpu.buffer("cell cursors", u64::from(rows_count + 1) * 4)?;
        let n = u64::from(count);
        let tmp = [
            gpu.buffer("tmp keys", n * 8)?,
            gpu.buffer("tmp info", n * 4)?,
            gpu.buffer("tmp planes", n * 16)?,
        ];
        let cells = SlabCells {
            rows,
            key: gpu.buffer("cell keys", n * 8)?,
            info: gpu.buffer("cell info", n * 4)?,
            plane: gpu.buffer("cell planes", n * 16)?,
            own,
            count,
        };
        let status = gpu.buffer("lift status", 16)?;
        let mut encoder = gpu.encoder();
        encoder.copy_buffer_to_buffer(&cells.rows, 0, &cursor, 0, u64::from(rows_count + 1) * 4);
        let sorted = [
            Bind::whole(3, &cells.rows),
            Bind::whole(4, &cursor),
            Bind::whole(5, &tmp[0]),
            Bind::whole(6, &tmp[1]),
            Bind::whole(7, &tmp[2]),
            Bind::whole(8, &cells.key),
            Bind::whole(9, &cells.info),
            Bind::whole(10, &cells.plane),
            Bind::whole(11, &status),
        ];
        for (w, n) in self.up.windows() {
            let [_, planes] = self.up.token_binds(w, n);
            let p = Params { base: w, ..params };
            let mut binds = sorted.to_vec();
            binds.push(Bind { slot: 1, ..planes });
            gpu.dispatch(&mut encoder, Stage::LiftCells, "scatter_cells", p, n, &binds)?;
        }
        let mut binds = sorted.to_vec();
        binds.push(Bind::whole(2, &extra_buf));
        gpu.dispatch(&mut encoder, Stage::LiftCells, "scatter_extra", params, extra_n, &binds)?;
        gpu.dispatch(&mut encoder, Stage::LiftCells, "sort_rows", params, count, &sorted)?;
        gpu.finish(encoder)?;
        if gpu.read_words(&[(&status, 0)])?[0] > 0 {
            // Two tokens cover one cell: the CPU's lift says which, in its own words.
            lift(self.tokens, self.grid)?;
            return Err(Error::token("two tokens cover the same decode cell"));
        }
        Ok(Fit::Done(cells))
    }

    /// The field of `slab`'s cells, uncertain values re-made on the host (and kept in `table`).
    /// With `raw`, the device's values are kept as they are (for the parity tests).
    fn field_slab(
        &self,
        slab: &Slab,
        cells: &SlabCells,
        table: &mut HostTable,
        stats: &mut GpuStats,
        raw: bool,
    ) -> Result<Fit<SlabField>> {
        let gpu = self.gpu;
        let res = self.grid.res();
        let h = self.grid.h() as f32;
        let plain = self.opts.field.averaging == Averaging::Plain;
        let margin = VALUE_MARGIN_ULPS * f32::EPSILON * (self.up.max_factor as f32 + 1.0) * h;
        let rows_count = slab.vertices.len() as u32 * (res + 1);
        let vrows = gpu.buffer("vertex rows", u64::from(rows_count + 1) * 4)?;
        let cell_binds = [
            Bind::whole(1, &cells.rows),
            Bind::whole(2, &cells.key),
            Bind::whole(3, &cells.info),
            Bind::whole(4, &cells.plane),
        ];
        let params =
            Params { flags: u32::from(plain), value_margin: margin, ..slab.params(self.grid) };
        let mut encoder = gpu.encoder();
        let mut binds = cell_binds.to_vec();
        binds.push(Bind::whole(5, &vrows));
        gpu.dispatch(
            &mut encoder,
            Stage::AverageField,
            "count_vertices",
            params,
            rows_count,
            &binds,
        )?;
        gpu.exclusive_scan(&mut encoder, &vrows, rows_count + 1)?;
        gpu.finish(encoder)?;
        let count = gpu.read_words(&[(&vrows, u64::from(rows_count))])?[0];
        if !self.fits(u64::from(count) * 12 + 4) {
            return Ok(Fit::TooBig);
        }
        let field = SlabField {
            rows: vrows,
            key: gpu.buffer("vertex keys", u64::from(count) * 8)?,
            value: gpu.buffer("vertex values", u64::from(count) * 4)?,
            corners: gpu.buffer("cell corners", u64::from(cells.count) * 32)?,
            count,
        };
        let host_keys: Vec<[u32; 2]> =
            table.entries.keys().map(|&k| [k as u32, (k >> 32) as u32]).collect();
        let host_values: Vec<f32> = table.entries.values().copied().collect();
        let host_keys = gpu.upload("host keys", bytemuck::cast_slice(&host_keys))?;
        let host_values = gpu.upload("host values", bytemuck::cast_slice(&host_values))?;
        let mut binds = cell_binds.to_vec();
        binds.extend([
            Bind::whole(5, &field.rows),
            Bind::whole(6, &field.key),
            Bind::whole(7, &field.value),
            Bind::whole(8, &field.corners),
            Bind::whole(9, &host_keys),
            Bind::whole(10, &host_values),
        ]);
        let records = run_list(gpu, UNCERTAIN_WORDS as u32, 0, |encoder, list, capacity| {
            let p = Params { capacity, host_count: table.entries.len() as u32, ..params };
            let mut binds = binds.clone();
            binds.push(Bind::whole(12, list));
            gpu.dispatch(encoder, Stage::AverageField, "write_vertices", p, rows_count, &binds)
        })?;
        if records.is_empty() || raw {
            return Ok(Fit::Done(field));
        }
        let exact =
            exact_vertex_values(self.tokens, self.grid, self.opts.field.averaging, &records);
        stats.vertices_rechecked += exact.len();
        let patches: Vec<[u32; 2]> = exact.iter().map(|e| [e.0, e.2.to_bits()]).collect();
        let patches_buf = gpu.upload("value patches", bytemuck::cast_slice(&patches))?;
        let mut encoder = gpu.encoder();
        let binds = [Bind::whole(7, &field.value), Bind::whole(11, &patches_buf)];
        let n = patches.len() as u32;
        gpu.dispatch(&mut encoder, Stage::AverageField, "patch_values", params, n, &binds)?;
        gpu.finish(encoder)?;
        table.add(&exact.iter().map(|e| (e.1, e.2)).collect::<Vec<_>>());
        Ok(Fit::Done(field))
    }

    fn view_binds<'b>(cells: &'b SlabCells, field: &'b SlabField) -> Vec<Bind<'b>> {
        vec![
            Bind::whole(1, &cells.rows),
            Bind::whole(2, &cells.key),
            Bind::whole(3, &cells.info),
            Bind::whole(4, &cells.plane),
            Bind::whole(5, &field.rows),
            Bind::whole(6, &field.key),
            Bind::whole(7, &field.value),
            Bind::whole(8, &field.corners),
        ]
    }

    /// Crack closing's first-round candidates of the cells `slab` owns (unsorted).
    fn candidates_slab(
        &self,
        slab: &Slab,
        cells: &SlabCells,
        field: &SlabField,
    ) -> Result<Vec<u64>> {
        let params = Params { base: cells.own.start, ..slab.params(self.grid) };
        // About one candidate per 64 cells at 512 (crack closing adds ~0.7 % of the cells, each
        // found from a few faces).
        let expected = cells.own.len() as u32 / 16;
        let items = run_list(self.gpu, 2, expected, |encoder, list, capacity| {
            let mut binds = Self::view_binds(cells, field);
            binds.push(Bind::whole(9, list));
            let p = Params { capacity, ..params };
            let n = cells.own.len() as u32;
            self.gpu.dispatch(encoder, Stage::CrackCandidates, "crack_candidates", p, n, &binds)
        })?;
        Ok(items.chunks_exact(2).map(|w| key_of([w[0], w[1]])).collect())
    }

    /// Marching cubes over the cells `slab` owns; `later` slabs follow it.
    fn mc_slab(
        &self,
        slab: &Slab,
        cells: &SlabCells,
        field: &SlabField,
        later: usize,
    ) -> Result<Fit<SlabMesh>> {
        let gpu = self.gpu;
        let own_n = cells.own.len() as u32;
        let params = Params { base: cells.own.start, ..slab.params(self.grid) };
        let counts = gpu.buffer("triangle counts", u64::from(own_n + 1) * 4)?;
        let view = Self::view_binds(cells, field);
        let mut encoder = gpu.encoder();
        let mut binds = view.clone();
        binds.extend([Bind::whole(9, &self.up.mc_table), Bind::whole(10, &counts)]);
        gpu.dispatch(&mut encoder, Stage::McClassify, "mc_classify", params, own_n, &binds)?;
        gpu.exclusive_scan(&mut encoder, &counts, own_n + 1)?;
        gpu.finish(encoder)?;
        let triangles = gpu.read_words(&[(&counts, u64::from(own_n))])?[0];
        let edge_slots = 3 * field.count + 1;
        if !self.fits(u64::from(triangles) * 12) || !self.fits(u64::from(edge_slots) * 4) {
            return Ok(Fit::TooBig);
        }
        let t = u64::from(triangles);
        let tri_edges = gpu.buffer("triangle edges", t * 12)?;
        let edge_index = gpu.buffer("edge index", u64::from(edge_slots) * 4)?;
        let mut encoder = gpu.encoder();
        let mut binds = view.clone();
        binds.extend([
            Bind::whole(9, &self.up.mc_table),
            Bind::whole(10, &counts),
            Bind::whole(11, &tri_edges),
            Bind::whole(12, &edge_index),
        ]);
        gpu.dispatch(&mut encoder, Stage::McEmit, "mc_emit", params, own_n, &binds)?;
        gpu.exclusive_scan(&mut encoder, &edge_index, edge_slots)?;
        gpu.finish(encoder)?;
        let vertices = gpu.read_words(&[(&edge_index, u64::from(edge_slots - 1))])?[0];
        if !self.fits(u64::from(vertices) * 12) {
            return Ok(Fit::TooBig);
        }
        let positions = gpu.buffer("positions", u64::from(vertices) * 12)?;
        let vertex_edges = gpu.buffer("vertex edges", u64::from(vertices) * 4)?;
        let mut encoder = gpu.encoder();
        let mut binds = view.clone();
        binds.extend([
            Bind::whole(9, &edge_index),
            Bind::whole(10, &positions),
            Bind::whole(11, &vertex_edges),
            Bind::whole(12, &tri_edges),
        ]);
        gpu.dispatch(
            &mut encoder,
            Stage::McVertices,
            "mc_positions",
            params,
            edge_slots - 1,
            &binds,
        )?;
        gpu.dispatch(&mut encoder, Stage::McVertices, "mc_remap", params, 3 * triangles, &binds)?;
        gpu.finish(encoder)?;
        let positions: Vec<f32> =
            read_u32(gpu, &positions, 0..3 * vertices)?.into_iter().map(f32::from_bits).collect();
        let tris = read_u32(gpu, &tri_edges, 0..3 * triangles)?;
        let edges = read_u32(gpu, &vertex_edges, 0..vertices)?;
        // Slab vertices of the first and last vertex planes, for welding to the neighbours.
        let res = self.grid.res();
        let last_row = (slab.vertices.len() as u32 - 1) * (res + 1);
        let seam = if later > 0 || slab.own.start > 0 {
            let w = gpu.read_words(&[
                (&field.rows, u64::from(res + 1)),
                (&field.rows, u64::from(last_row)),
            ])?;
            (
                read_u64(gpu, &field.key, 0..w[0])?,
                (w[1], read_u64(gpu, &field.key, w[1]..field.count)?),
            )
        } else {
            (Vec::new(), (field.count, Vec::new()))
        };
        Ok(Fit::Done(SlabMesh {
            positions: positions.chunks_exact(3).map(Vec3::from_slice).collect(),
            edges,
            triangles: tris.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(),
            first_plane: seam.0,
            last_plane: seam.1,
        }))
    }
}

/// The keys of `grown` (ascending) whose x lies in `planes`.
fn grown_in(grown: &[u64], planes: Range<u32>) -> &[u64] {
    let lo = grown.partition_point(|&k| k < pack(p2v_core::glam::UVec3::new(planes.start, 0, 0)));
    let hi = grown.partition_point(|&k| k < pack(p2v_core::glam::UVec3::new(planes.end, 0, 0)));
    &grown[lo..hi]
}

/// Words `range` of `buffer`.
fn read_u32(gpu: &Gpu, buffer: &wgpu::Buffer, range: Range<u32>) -> Result<Vec<u32>> {
    let bytes =
        gpu.read(buffer, u64::from(range.start) * 4, u64::from(range.end - range.start) * 4)?;
    Ok(bytemuck::pod_collect_to_vec(&bytes))
}

/// Packed keys `range` of a key buffer (two words each, low first).
fn read_u64(gpu: &Gpu, buffer: &wgpu::Buffer, range: Range<u32>) -> Result<Vec<u64>> {
    let bytes =
        gpu.read(buffer, u64::from(range.start) * 8, u64::from(range.end - range.start) * 8)?;
    Ok(bytemuck::pod_collect_to_vec(&bytes))
}

/// A mesh vertex of a slab by its grid edge: (lower vertex key, axis).
type EdgeKey = (u64, u32);

/// Welds the slab meshes (in x order) into one mesh: vertices in global grid-edge order, as the
/// CPU orders them, seam vertices shared.
fn weld(mut meshes: Vec<SlabMesh>) -> TriMesh {
    if meshes.len() == 1 {
        let m = meshes.remove(0);
        return TriMesh { positions: m.positions, triangles: m.triangles };
    }
    let mut positions = Vec::new();
    let mut global: Vec<Vec<u32>> = Vec::with_capacity(meshes.len());
    // The previous slab's last-plane vertices, not yet placed: (edge, position, local index).
    let mut pending: Vec<(EdgeKey, Vec3, usize)> = Vec::new();
    let count = meshes.len();
    for (s, m) in meshes.iter().enumerate() {
        let mut map = vec![u32::MAX; m.positions.len()];
        let edge_key = |i: usize| -> Option<EdgeKey> {
            let (v, axis) = ((m.edges[i] / 3) as usize, m.edges[i] % 3);
            if v < m.first_plane.len() {
                return Some((m.first_plane[v], axis));
            }
            let (start, keys) = &m.last_plane;
            (v >= *start as usize).then(|| (keys[v - *start as usize], axis))
        };
        let first_end = if s == 0 {
            0
        } else {
            (0..m.positions.len())
                .take_while(|&i| (m.edges[i] / 3) < m.first_plane.len() as u32)
                .count()
        };
        let last_start = if s + 1 == count {
            m.positions.len()
        } else {
            (0..m.positions.len())
                .find(|&i| m.edges[i] / 3 >= m.last_plane.0)
                .unwrap_or(m.positions.len())
        };
        // The seam with the previous slab: merge its last plane with this first plane.
        let head: Vec<(EdgeKey, usize)> =
            (0..first_end).filter_map(|i| edge_key(i).map(|k| (k, i))).collect();
        let mut prev_map = global.last_mut();
        let (mut a, mut b) = (0, 0);
        while a < pending.len() || b < head.len() {
            let take_prev = b >= head.len() || (a < pending.len() && pending[a].0 <= head[b].0);
            let index = positions.len() as u32;
            if take_prev {
                let (k, p, local) = pending[a];
                positions.push(p);
                if let Some(pm) = prev_map.as_deref_mut() {
                    pm[local] = index;
                }
                if b < head.len() && head[b].0 == k {
                    map[head[b].1] = index;
                    b += 1;
                }
                a += 1;
            } else {
                positions.push(m.positions[head[b].1]);
                map[head[b].1] = index;
                b += 1;
            }
        }
        pending.clear();
        for (i, slot) in map.iter_mut().enumerate().take(last_start).skip(first_end) {
            *slot = positions.len() as u32;
            positions.push(m.positions[i]);
        }
        for i in last_start..m.positions.len() {
            if let Some(k) = edge_key(i) {
                pending.push((k, m.positions[i], i));
            }
        }
        global.push(map);
    }
    let mut triangles = Vec::new();
    for (m, map) in meshes.iter().zip(&global) {
        triangles.extend(m.triangles.iter().map(|t| t.map(|v| map[v as usize])));
    }
    TriMesh { positions, triangles }
}
