//! Decoder-aware refinement of the coarsest tokens of a pyramid (SPEC §4).
//!
//! A coarse token's plane is lifted onto the `r_max` grid, and the decoder averages plane
//! values per fine vertex over the incident fine cells: inside a coarse voxel's core the field
//! is its own plane, but in the outer quarter on every side it blends into the planes of the
//! neighbours. A plane fitted to its own patch alone ([`crate::encode::pivot::PlaneRule::PatchFit`])
//! ignores that blend, and on a surface curved everywhere most of the error sits there
//! (measured on rocker-arm's pyramid-512: samples in level-128 blocks within `h/4` of a voxel
//! wall had a mean error 1.5× that of the voxels' cores, and 76 % of the total).
//! [`refine_planes`] chooses the coarse planes jointly so that the field the decoder will make
//! vanishes on the surface.
//!
//! **Model.** For a point `x` on the surface, the decoded field `F(x)` is the trilinear
//! interpolation of the 8 corner values of its fine cell, each the mean over the incident
//! coarse voxels of their planes (over the unmoved ones where any touch the corner, as
//! [`crate::decode::field::Averaging::PreferUnmoved`] does). With every token's plane written as
//! `(n + t₁e₁ + t₂e₂)·(x − c) + d` (`e₁, e₂` tangents of its current normal `n`), `F(x)` is
//! linear in the unknowns `u = (d, t₁h, t₂h)` of at most 8 tokens. [`refine_planes`] minimizes
//! `Σₓ F(x)² + μ Σ |u − u₀|²` over the unmoved tokens' unknowns by block Gauss–Seidel, starting
//! from and pulled towards the current planes `u₀` ([`REFINE_PULL`]), and writes each plane
//! back as its pivot, the foot of the voxel centre on it, kept a feasible unmoved pivot of the
//! same sign. Moved tokens stay: the decoder trusts them less, and their planes are not
//! tangent planes anyway. The model leaves out the finer levels: at a seam the decoder
//! averages with finer planes instead, which the refinement, run before the allocation, does
//! not know.
//!
//! Measured on rocker-arm at all-128 (every block coarse, decoded at 512): offsets alone
//! lowered p2s by 4.8 %, offsets and normals by 17 %, both with 2M random points.
//!
//! **Points.** The fit needs the surface covered evenly at the scale of the fine cells: random
//! samples leave gaps and the fit follows their noise (same setting: 100k random samples
//! lowered p2s by 2.6 %, 100k [`even_points`] by 5.1 %, 200k by 8.3 %).
//!
//! **Determinism.** Tokens are updated in 8 colours by voxel parity: a point's field depends on
//! the tokens of a 2×2×2 block of voxels at most, which holds one token of each colour, so the
//! tokens of one colour never share a point and are solved in parallel, each from the same
//! residuals whatever the thread count; residuals are then updated in token order.
//!
//! Cost: `O(P + V)` per sweep for `P` points and `V` coarse tokens, [`REFINE_SWEEPS`] sweeps
//! (on igea's pyramid-512, one thread: 85 ms plus 9 ms for the points, of a 1.2 s encode; the
//! error score reads the same points, which saves the 45 ms of the score samples).

use glam::{DVec3, UVec3, Vec3};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};

use crate::decode::lift::is_moved;
use crate::encode::pivot::{PivotOptions, Pivots};
use crate::geom::grid::CellIndex;
use crate::geom::grid::{Grid, group_by_bucket, pack, unpack};
use crate::geom::mesh::TriMesh;

/// Points [`even_points`] spreads over the surface for [`refine_planes`], about 4–9 per
/// coarse token of the real meshes. Measured on rocker-arm's pyramid-512, p2s against
/// pivot-256: 100k points 1.001, 150k 0.983, 175k 0.977, 200k 0.969; the refinement's time
/// grows in proportion.
pub const REFINE_POINTS: usize = 175_000;

/// The points [`even_points`] spreads for the refinement of the tokens of level `r`:
/// [`REFINE_POINTS`] up to 128, and `r/128` times as many above, half as many per token at 256
/// as at 128: on a budgeted pyramid-512 (budget 0.2) of spot, as many per token gave p2s
/// 0.0139 instead of 0.0143, fandisk 0.0090 either way, for 0.45 s more of igea's encode
/// (1.05 s against 0.58 s of refinement at 256).
pub fn level_points(r: u32) -> usize {
    let more = (f64::from(r) / 128.0).max(1.0);
    (REFINE_POINTS as f64 * more) as usize
}

/// Gauss–Seidel sweeps of [`refine_planes`]: on rocker-arm's pyramid-512 with 200k points,
/// one sweep reached p2s 0.977 of pivot-256's, two 0.969 and four 0.969.
pub const REFINE_SWEEPS: usize = 2;

/// Weight `μ` of the pull towards the initial planes, against a point's weight of 1 (a point in
/// a voxel's core has coefficient 1 on its token's centre value): it keeps tokens that few
/// points constrain where they were.
pub const REFINE_PULL: f64 = 1.0;

/// `n` points spread evenly over `mesh`, deterministically: each triangle gets a number of
/// points in proportion to its area (systematic rounding with a running remainder, so counts
/// add up to about `n`), placed by the R2 low-discrepancy sequence folded into the triangle.
/// Every point stands for the same area.
pub fn even_points(mesh: &TriMesh, n: usize) -> Vec<Vec3> {
    even_points_from(mesh, n, 0)
}

/// [`even_points`] from the `skip`-th term of each triangle's sequence on: with `skip` at least
/// the points any triangle gets, a point set disjoint from [`even_points`]' and as even, to
/// measure a fit on points it was not fitted to.
pub fn even_points_from(mesh: &TriMesh, n: usize, skip: usize) -> Vec<Vec3> {
    let areas: Vec<f64> = (0..mesh.triangles.len())
        .into_par_iter()
        .map(|t| {
            let [a, b, c] = mesh.corners(t).map(Vec3::as_dvec3);
            0.5 * (b - a).cross(c - a).length()
        })
        .collect();
    let total: f64 = areas.iter().sum();
    if !(total > 0.0 && total.is_finite()) || n == 0 {
        return Vec::new();
    }
    let per_point = total / n as f64;
    let mut ends = Vec::with_capacity(areas.len());
    let (mut carry, mut count) = (0.5f64, 0usize);
    for a in &areas {
        carry += a / per_point;
        let k = carry.floor();
        carry -= k;
        count += k as usize;
        ends.push(count);
    }
    let mut points = vec![Vec3::ZERO; count];
    let mut slices: Vec<&mut [Vec3]> = Vec::with_capacity(areas.len());
    let mut rest = &mut points[..];
    let mut begin = 0;
    for &end in &ends {
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(end - begin);
        slices.push(head);
        rest = tail;
        begin = end;
    }
    // R2: the additive recurrence of the plastic number's powers (Roberts 2018).
    const R2: [f64; 2] = [0.754_877_666_246_692_7, 0.569_840_290_998_053_3];
    slices.into_par_iter().enumerate().for_each(|(t, out)| {
        let [a, b, c] = mesh.corners(t).map(Vec3::as_dvec3);
        for (j, p) in out.iter_mut().enumerate() {
            let k = (j + 1 + skip) as f64;
            let (mut u, mut v) = ((0.5 + k * R2[0]).fract(), (0.5 + k * R2[1]).fract());
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            *p = (a + u * (b - a) + v * (c - a)).as_vec3();
        }
    });
    points
}

/// `points` grouped by the row `(i, j)` of their voxel of `grid`, rows in key order, each row's
/// points in their order (a counting sort, `O(P + r²)`): the tokens are in key order, so the
/// fields of points in this order read the planes and the cell index nearly in memory order,
/// where the triangles' order reads them all over.
pub fn in_row_order(points: &[Vec3], grid: Grid) -> Vec<Vec3> {
    let res = grid.res() as usize;
    // The rows found once, in parallel: the counting sort walks the points twice.
    let rows: Vec<u32> = points
        .par_iter()
        .map(|&p| {
            let c = grid.cell_of(p);
            c.x * grid.res() + c.y
        })
        .collect();
    group_by_bucket(res * res, rows.iter().zip(points).map(|(&r, &p)| (r as usize, p))).1
}

/// A token's plane as the decoder reads it, with the frame of its unknowns.
struct Plane {
    /// Voxel centre.
    c: DVec3,
    /// Unit normal.
    n: DVec3,
    /// Tangents of `n`.
    e1: DVec3,
    e2: DVec3,
    /// Value at `c`.
    d: f64,
    /// Whether the decoder takes the pivot for a moved one ([`crate::decode::lift::lift_token`]).
    moved: bool,
}

impl Plane {
    /// The plane of token `t` of `pivots`, read as [`crate::decode::lift::lift_token`] does.
    fn of(pivots: &Pivots, t: usize, opts: &PivotOptions) -> Plane {
        let grid = pivots.grid;
        let h = grid.h();
        let p = pivots.points[t].as_dvec3();
        let idx = unpack(pivots.keys[t]);
        let c = grid.cell_center(idx);
        let dist = (c - p).length();
        let s = f64::from(pivots.signs[t]);
        let n = if dist > 0.0 { s * (c - p) / dist } else { DVec3::Z };
        let moved = dist == 0.0 || is_moved(p, grid.vertex_pos(idx), dist, h, &(*opts).into());
        let (e1, e2) = n.any_orthonormal_pair();
        Plane { c, n, e1, e2, d: s * dist, moved }
    }

    /// The unit normal and centre value of the plane with unknowns `u` (grid spacing `h`).
    fn with(&self, u: [f64; 3], h: f64) -> (DVec3, f64) {
        let raw = self.n + (u[1] * self.e1 + u[2] * self.e2) / h;
        let len = raw.length();
        (raw / len, u[0] / len)
    }
}

/// Whether a plane of unit normal `n` and centre value `d` makes a pivot that the decoder reads
/// back as that plane and as unmoved: on the side of sign `sign`, farther than `center_eps`
/// (with a margin) from the centre, and its foot `c − d n` clear of the walls of the voxel
/// shrunk by `wall_eps` by as much again.
fn feasible(n: DVec3, d: f64, sign: f64, h: f64, opts: &PivotOptions) -> bool {
    let reach = (0.5 - 2.0 * opts.wall_eps) * h / n.abs().max_element();
    d * sign > 1.2 * opts.center_eps * h && d.abs() < reach
}

/// Most tokens one point's field depends on: the coarse voxels of a 2×2×2 block.
const MAX_TERMS: usize = 8;

/// How one point's decoded field changes with the unknowns: `Σ coefs[k] · Δu[tokens[k]]`, at
/// most one term per colour ([`colour`]) of voxel, stored at that colour; token [`NONE`] where
/// no voxel of the colour counts.
#[derive(Clone, Copy)]
struct Row {
    tokens: [u32; MAX_TERMS],
    coefs: [[f32; 3]; MAX_TERMS],
}

/// No token.
const NONE: u32 = u32::MAX;

/// Per set of axes (bits as in [`row_at`]'s slots: `x` 4, `y` 2, `z` 1), the slots offset along
/// those axes alone, as a bit set of slots.
const SLOTS_WITHIN: [u8; 8] = {
    let mut out = [0u8; 8];
    let mut axes = 0;
    while axes < 8 {
        let mut s = 0;
        while s < 8 {
            if s & !axes == 0 {
                out[axes] |= 1 << s;
            }
            s += 1;
        }
        axes += 1;
    }
    out
};

/// The colour of voxel `v`: its parity per axis. The voxels of a 2×2×2 block have 8 colours.
fn colour(v: UVec3) -> usize {
    ((v.x & 1) | (v.y & 1) << 1 | (v.z & 1) << 2) as usize
}

/// The field at `x` that the tokens `planes` (keys `keys`, found through `index`, of grid
/// `grid`) make when lifted onto `fine`: its [`Row`] of the unknowns (left empty unless `ROW`:
/// the check of a fit reads values only) and its value.
fn row_at<const ROW: bool>(
    x: Vec3,
    planes: &[Plane],
    keys: &[u64],
    index: &CellIndex,
    grid: Grid,
    fine: Grid,
) -> (Row, f64) {
    let (res, m, h) = (grid.res(), fine.res() / grid.res(), grid.h());
    let f = fine.cell_of(x);
    // Levels a power of two apart (every named preset) take a shift and a mask instead of six
    // integer divisions by a divisor the compiler does not know: igea pyramid-512, one thread,
    // block scores 0.244 -> 0.232 s.
    let (voxel, local) =
        if m.is_power_of_two() { (f >> m.trailing_zeros(), f & (m - 1)) } else { (f / m, f % m) };
    let q = (x.as_dvec3() + 0.5) * f64::from(fine.res()) - f.as_dvec3();
    // The cell's corners touch the voxels at offsets lo..=hi per axis from its own: 0 and at
    // most one of ±1, so the bits |offset| number them.
    let lo: [i32; 3] = std::array::from_fn(|a| -i32::from(local[a] == 0 && voxel[a] > 0));
    let hi: [i32; 3] = std::array::from_fn(|a| i32::from(local[a] == m - 1 && voxel[a] + 1 < res));
    let slot = |d: [i32; 3]| (d[0].abs() * 4 + d[1].abs() * 2 + d[2].abs()) as usize;
    let mut tokens = [u32::MAX; 8];
    // The slots as bit sets: those with a token, and those with an unmoved one (read here,
    // as each token is found: the planes lie far apart in memory).
    let (mut present, mut unmoved) = (0u8, 0u8);
    // A row's voxels lie in `z` order, so one search per row finds both of its voxels.
    let z = (voxel.z as i32 + lo[2]) as u32;
    for dx in lo[0]..hi[0] + 1 {
        for dy in lo[1]..hi[1] + 1 {
            let (i, j) = ((voxel.x as i32 + dx) as u32, (voxel.y as i32 + dy) as u32);
            let mut run = index.row_from(keys, i, j, z);
            for dz in lo[2]..hi[2] + 1 {
                let v = UVec3::new(i, j, (voxel.z as i32 + dz) as u32);
                if run.start < run.end && keys[run.start] == pack(v) {
                    let s = slot([dx, dy, dz]);
                    tokens[s] = run.start as u32;
                    present |= 1 << s;
                    unmoved |= u8::from(!planes[run.start].moved) << s;
                    run.start += 1;
                }
            }
        }
    }
    // Per voxel slot: the total weight `α` of its plane in the field at `x` and the
    // weighted sum `β` of the corner positions it is read at (from the first corner).
    let mut alpha = [0.0f64; 8];
    let mut beta = [DVec3::ZERO; 8];
    let origin = fine.vertex_pos(f);
    let axes = (0..3).fold(0usize, |b, a| b | usize::from(lo[a] != hi[a]) << (2 - a));
    let complete = SLOTS_WITHIN[axes] & !unmoved == 0;
    if complete {
        // Every voxel of the block carries an unmoved plane: each corner's mean is over all
        // the voxels it touches, and `α`, `β` factor per axis into (weight, weighted offset)
        // of the own voxel (bit 0) and of the neighbour (bit 1).
        let factors: [[(f64, f64); 2]; 3] = std::array::from_fn(|a| {
            let q = q[a];
            if lo[a] < 0 {
                [(0.5 * (1.0 + q), q), (0.5 * (1.0 - q), 0.0)]
            } else if hi[a] > 0 {
                [(1.0 - 0.5 * q, 0.5 * q), (0.5 * q, 0.5 * q)]
            } else {
                [(1.0, q), (0.0, 0.0)]
            }
        });
        for s in (0..8).filter(|s| s & !axes == 0) {
            let bit = [s >> 2 & 1, s >> 1 & 1, s & 1];
            let f: [(f64, f64); 3] = std::array::from_fn(|a| factors[a][bit[a]]);
            alpha[s] = f[0].0 * f[1].0 * f[2].0;
            beta[s] = fine.h()
                * DVec3::new(
                    f[0].1 * f[1].0 * f[2].0,
                    f[0].0 * f[1].1 * f[2].0,
                    f[0].0 * f[1].0 * f[2].1,
                );
        }
    }
    // The slots that `alpha` and `beta` hold, in both cases below.
    let mut used = SLOTS_WITHIN[axes];
    if !complete {
        // A corner at local vertex index 0 (m) also touches the voxel before (after) it along
        // that axis, where there is one: then `lo < 0` (`hi > 0`). The slots it reads are
        // those offset along such axes alone.
        let before = (0..3).fold(0u8, |b, a| b | u8::from(lo[a] < 0) << (2 - a));
        let after = (0..3).fold(0u8, |b, a| b | u8::from(hi[a] > 0) << (2 - a));
        used = 0;
        // Per axis, the trilinear weight of the cell's lower and upper corners, and their
        // offsets from its first corner.
        let weights: [[f64; 2]; 3] = std::array::from_fn(|a| [1.0 - q[a], q[a]]);
        let offsets = [0.0, fine.h()];
        for o in 0..8usize {
            let bit = [o & 1, (o >> 1) & 1, o >> 2];
            let w = weights[0][bit[0]] * weights[1][bit[1]] * weights[2][bit[2]];
            // The corner's offset as slot bits (x 4, y 2, z 1).
            let high = (bit[0] << 2 | bit[1] << 1 | bit[2]) as u8;
            let within = SLOTS_WITHIN[usize::from(after & high | before & !high & 7)];
            let read = if unmoved & within != 0 { unmoved & within } else { present & within };
            used |= read;
            let share = w / f64::from(read.count_ones().max(1));
            let corner = DVec3::new(offsets[bit[0]], offsets[bit[1]], offsets[bit[2]]);
            // Set bits in rising order: one branch per slot read, not per slot.
            let mut rest = read;
            while rest != 0 {
                let s = rest.trailing_zeros() as usize;
                rest &= rest - 1;
                alpha[s] += share;
                beta[s] += share * corner;
            }
        }
    }
    let mut row = Row { tokens: [NONE; MAX_TERMS], coefs: [[0.0; 3]; MAX_TERMS] };
    let mut value = 0.0;
    while used != 0 {
        let s = used.trailing_zeros() as usize;
        used &= used - 1;
        if alpha[s] == 0.0 {
            continue;
        }
        let plane = &planes[tokens[s] as usize];
        // Σ share (v − c) over the corners that read this plane.
        let r = beta[s] + alpha[s] * (origin - plane.c);
        value += plane.n.dot(r) + alpha[s] * plane.d;
        if !ROW {
            continue;
        }
        // The voxel is one step from `voxel` along the axes of the set bits of `s`, either way:
        // the same parity.
        let k = colour(voxel + UVec3::new(s as u32 >> 2, (s as u32 >> 1) & 1, s as u32 & 1));
        row.tokens[k] = tokens[s];
        row.coefs[k] =
            [alpha[s] as f32, (plane.e1.dot(r) / h) as f32, (plane.e2.dot(r) / h) as f32];
    }
    (row, value)
}

/// The field that the tokens `pivots` make at `points` (normalized frame) when lifted onto the
/// grid of resolution `r_max`, as [`refine_planes`] models it: its error at points it was not
/// fitted to. Cost `O(P)` after `O(V)` for the planes.
pub fn lifted_field(pivots: &Pivots, points: &[Vec3], r_max: u32, opts: &PivotOptions) -> Vec<f64> {
    let Ok(fine) = Grid::new(r_max) else { return vec![0.0; points.len()] };
    let index = CellIndex::new(pivots.grid.res(), &pivots.keys);
    let planes: Vec<Plane> =
        (0..pivots.len()).into_par_iter().map(|t| Plane::of(pivots, t, opts)).collect();
    points
        .par_iter()
        .map(|&x| row_at::<false>(x, &planes, &pivots.keys, &index, pivots.grid, fine).1)
        .collect()
}

/// The inverse of a symmetric positive definite 3×3 matrix (adjugate over determinant).
fn inverse3(m: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let cof = |r: usize, c: usize| {
        let (r1, r2, c1, c2) = ((r + 1) % 3, (r + 2) % 3, (c + 1) % 3, (c + 2) % 3);
        m[r1][c1] * m[r2][c2] - m[r1][c2] * m[r2][c1]
    };
    let det = m[0][0] * cof(0, 0) + m[0][1] * cof(0, 1) + m[0][2] * cof(0, 2);
    std::array::from_fn(|i| std::array::from_fn(|j| cof(j, i) / det))
}

/// Refines the planes of the unmoved tokens of `coarse` (module docs) so that their field,
/// lifted onto the grid of resolution `r_max`, vanishes at `points` (normalized frame, each
/// standing for the same area). Returns each point's field value after.
pub fn refine_planes(
    coarse: &mut Pivots,
    points: &[Vec3],
    r_max: u32,
    opts: &PivotOptions,
) -> Vec<f64> {
    let grid = coarse.grid;
    let h = grid.h();
    let Ok(fine) = Grid::new(r_max) else { return vec![0.0; points.len()] };
    let n = coarse.len();
    let index = CellIndex::new(grid.res(), &coarse.keys);
    let planes: Vec<Plane> = (0..n).into_par_iter().map(|t| Plane::of(coarse, t, opts)).collect();
    let (rows, residual): (Vec<Row>, Vec<f64>) = points
        .par_iter()
        .map(|&x| row_at::<true>(x, &planes, &coarse.keys, &index, grid, fine))
        .unzip();
    let (start, entries) = points_by_token(&rows, n);
    let initial: Vec<[f64; 3]> = planes.iter().map(|p| [p.d, 0.0, 0.0]).collect();
    let mut u = initial.clone();
    drop(rows);
    let free: Vec<bool> =
        planes.iter().map(|p| !p.moved && feasible(p.n, p.d, p.d.signum(), h, opts)).collect();
    let mut colours: [Vec<u32>; 8] = Default::default();
    for t in 0..n {
        if free[t] && start[t + 1] > start[t] {
            let v = unpack(coarse.keys[t]);
            colours[colour(v)].push(t as u32);
        }
    }
    // The normal equations' matrix of each token is fixed: `μ I + Σ a aᵀ` over its points.
    let inverses: Vec<[[f64; 3]; 3]> = (0..n)
        .into_par_iter()
        .map(|t| {
            let mut hess = [[0.0f64; 3]; 3];
            for (a, row) in hess.iter_mut().enumerate() {
                row[a] = REFINE_PULL;
            }
            for (_, a) in &entries[start[t]..start[t + 1]] {
                let a = a.map(f64::from);
                for i in 0..3 {
                    for j in 0..3 {
                        hess[i][j] += a[i] * a[j];
                    }
                }
            }
            inverse3(hess)
        })
        .collect();
    // Within a colour no two tokens share a point, so each token updates the residuals of its
    // own points as soon as its step is known, in parallel: the same values, in the same
    // order per point, as one update after another.
    let residual: Vec<AtomicU64> =
        residual.into_par_iter().map(|r| AtomicU64::new(r.to_bits())).collect();
    let read = |p: u32| f64::from_bits(residual[p as usize].load(Ordering::Relaxed));
    for _ in 0..REFINE_SWEEPS {
        for tokens in &colours {
            let steps: Vec<(u32, [f64; 3])> = tokens
                .par_iter()
                .filter_map(|&t| {
                    let t = t as usize;
                    let mut grad: [f64; 3] =
                        std::array::from_fn(|a| REFINE_PULL * (u[t][a] - initial[t][a]));
                    for (p, a) in &entries[start[t]..start[t + 1]] {
                        let r = read(*p);
                        for i in 0..3 {
                            grad[i] += f64::from(a[i]) * r;
                        }
                    }
                    let inv = &inverses[t];
                    let step: [f64; 3] = std::array::from_fn(|i| {
                        inv[i][0] * grad[0] + inv[i][1] * grad[1] + inv[i][2] * grad[2]
                    });
                    let plane = &planes[t];
                    // Halve the step until the plane is a feasible unmoved pivot.
                    let mut scale = 1.0;
                    while scale > 0.01 {
                        let next: [f64; 3] = std::array::from_fn(|a| u[t][a] - scale * step[a]);
                        let (normal, d) = plane.with(next, h);
                        if feasible(normal, d, plane.d.signum(), h, opts) {
                            let d: [f64; 3] = std::array::from_fn(|a| next[a] - u[t][a]);
                            for (p, a) in &entries[start[t]..start[t + 1]] {
                                let r =
                                    read(*p) + (0..3).map(|i| f64::from(a[i]) * d[i]).sum::<f64>();
                                residual[*p as usize].store(r.to_bits(), Ordering::Relaxed);
                            }
                            return Some((t as u32, d));
                        }
                        scale *= 0.5;
                    }
                    None
                })
                .collect();
            for (t, d) in steps {
                for a in 0..3 {
                    u[t as usize][a] += d[a];
                }
            }
        }
    }
    let residual: Vec<f64> =
        residual.into_par_iter().map(|r| f64::from_bits(r.into_inner())).collect();
    for t in 0..n {
        if free[t] && u[t] != initial[t] {
            let (normal, d) = planes[t].with(u[t], h);
            coarse.points[t] = (planes[t].c - d * normal).as_vec3();
        }
    }
    residual
}

/// The terms of `rows` per token, for the `n` tokens: `entries[start[t]..start[t + 1]]` holds
/// token `t`'s `(point, coefficients)` in point order. Tokens are cut into one range per thread
/// of about equal entries, and each range scans every row for its own tokens, so the order
/// within a token is the points' whatever the thread count.
fn points_by_token(rows: &[Row], n: usize) -> (Vec<usize>, Vec<(u32, [f32; 3])>) {
    let counts: Vec<AtomicU32> = (0..n).map(|_| AtomicU32::new(0)).collect();
    rows.par_iter().for_each(|r| {
        for &t in r.tokens.iter().filter(|&&t| t != NONE) {
            counts[t as usize].fetch_add(1, Ordering::Relaxed);
        }
    });
    let mut start = vec![0usize; n + 1];
    for (t, c) in counts.into_iter().enumerate() {
        start[t + 1] = start[t] + c.into_inner() as usize;
    }
    let total = start[n];
    let ranges = rayon::current_num_threads().max(1);
    let bounds: Vec<usize> = (0..=ranges)
        .map(|j| {
            if j == ranges { n } else { start.partition_point(|&s| s < j * total / ranges).min(n) }
        })
        .collect();
    let mut entries = vec![(0u32, [0.0f32; 3]); total];
    let mut parts = Vec::with_capacity(ranges);
    let mut rest = &mut entries[..];
    for w in bounds.windows(2) {
        let (t0, t1) = (w[0], w[1]);
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(start[t1] - start[t0]);
        parts.push((t0, t1, head));
        rest = tail;
    }
    parts.into_par_iter().for_each(|(t0, t1, out)| {
        let mut fill: Vec<usize> = start[t0..t1].iter().map(|&s| s - start[t0]).collect();
        for (p, r) in rows.iter().enumerate() {
            for (&t, a) in r.tokens.iter().zip(&r.coefs) {
                let t = t as usize;
                if (t0..t1).contains(&t) {
                    out[fill[t - t0]] = (p as u32, *a);
                    fill[t - t0] += 1;
                }
            }
        }
    });
    (start, entries)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::closest::test_meshes::{icosphere, rng};
    use rand::Rng;

    /// The field [`row_at`] models is the decoder's: the tokens of a coarse grid lifted onto
    /// the fine one ([`crate::decode::lift::lift`]), averaged per vertex
    /// ([`crate::decode::field::average_field`]) and interpolated trilinearly, at any point of
    /// a covered cell. On a lumpy sphere's tokens: moved and unmoved ones, and voxels with
    /// some of their neighbours missing, at 2, 3 and 4 fine cells per voxel (3: the division
    /// where the levels are not a power of two apart).
    #[test]
    fn the_modelled_field_is_the_decoders_field() {
        use crate::decode::field::{FieldOptions, average_field};
        use crate::encode::{EncodeOptions, Preset, encode_with};
        let mut r = rng(11);
        let sphere = icosphere(3, 0.4);
        let positions = sphere.positions.iter().map(|&p| p * r.random_range(0.6..1.0f32));
        let mesh = TriMesh::new(positions.collect(), sphere.triangles).expect("mesh");
        let opts = EncodeOptions { preset: Preset::Pivot { res: 16 }, ..EncodeOptions::default() };
        let stages = &mut crate::Stages::default();
        let tokens = encode_with(&mesh, &opts, None, stages).expect("encode").tokens;
        let grid = Grid::new(16).expect("grid");
        let mut order: Vec<usize> = (0..tokens.len()).collect();
        order.sort_by_key(|&t| pack(grid.cell_of(tokens.pivots[t])));
        let pivots = Pivots {
            grid,
            keys: order.iter().map(|&t| pack(grid.cell_of(tokens.pivots[t]))).collect(),
            points: order.iter().map(|&t| tokens.pivots[t]).collect(),
            signs: order.iter().map(|&t| tokens.signs[t]).collect(),
            stats: Default::default(),
        };
        let index = CellIndex::new(16, &pivots.keys);
        let planes: Vec<Plane> =
            (0..pivots.len()).map(|t| Plane::of(&pivots, t, &opts.pivot)).collect();
        assert!(planes.iter().any(|p| p.moved) && planes.iter().any(|p| !p.moved));
        for r_max in [32, 48, 64] {
            let fine = Grid::new(r_max).expect("grid");
            let lifted = crate::decode::lift::lift(&tokens, fine).expect("lift");
            let field = average_field(&lifted, fine, &FieldOptions::default());
            let mut worst = 0.0f64;
            for _ in 0..4000 {
                let cell = unpack(lifted.keys[r.random_range(0..lifted.len())]);
                let q = DVec3::new(r.random(), r.random(), r.random());
                let x = (fine.vertex_pos(cell) + q * fine.h()).as_vec3();
                // The point as the model reads it: `q` again, from `x` in `f32`.
                let f = fine.cell_of(x);
                let q = (x.as_dvec3() + 0.5) * f64::from(r_max) - f.as_dvec3();
                let decoded: f64 = (0..8u32)
                    .map(|o| {
                        let off = UVec3::new(o & 1, (o >> 1) & 1, o >> 2);
                        let v = field.vertex(f + off).expect("a corner of a covered cell");
                        let w: f64 =
                            (0..3).map(|a| if off[a] == 1 { q[a] } else { 1.0 - q[a] }).product();
                        w * f64::from(field.values[v])
                    })
                    .sum();
                let (_, value) = row_at::<false>(x, &planes, &pivots.keys, &index, grid, fine);
                let (row, with_row) = row_at::<true>(x, &planes, &pivots.keys, &index, grid, fine);
                assert_eq!(value, with_row);
                assert!(row.tokens.iter().any(|&t| t != NONE));
                worst = worst.max((value - decoded).abs() / fine.h());
            }
            // The decoder's values are `f32` and snapped to zero below `1e-4 h`.
            assert!(worst < 2e-4, "r_max {r_max}: off by {worst} h");
        }
    }

    #[test]
    fn even_points_cover_each_triangle_in_proportion_to_its_area() {
        // A unit cube: 12 triangles of area 1/2 each.
        let cube = crate::io::tests::cube();
        let points = even_points(&cube, 1200);
        assert_eq!(points.len(), 1200);
        assert_eq!(points, even_points(&cube, 1200));
        for face in 0..3 {
            for side in [0.0, 1.0] {
                let on = points.iter().filter(|p| (p[face] - side).abs() < 1e-6).count();
                assert!((198..=202).contains(&on), "{on} points on face {face}={side}");
            }
        }
        assert!(points.iter().all(|p| p.cmpge(Vec3::ZERO).all() && p.cmple(Vec3::ONE).all()));
    }
}
