//! Pivots (SPEC §2, paper §3.1): per active voxel, the closest surface point `p` of its centre
//! `c`, moved strictly inside the voxel, and the sign `s` of `c` (+1 outside, -1 inside).
//!
//! The decoder reads a token as the plane whose foot from `c` is `p`:
//! `{x : (x - p)·n = 0}` with `n = s (c - p) / |c - p|`. When the closest point `p0` lies inside
//! the voxel this is exactly the tangent plane at `p0`, so planar surfaces are reproduced
//! exactly. Two cases need the feasibility rules:
//!
//! - `p0` outside the voxel (the surface grazes an edge or corner of it): the tangent plane
//!   cannot be represented, because a plane's foot from `c` is unique. Following the paper, `p`
//!   comes from alternating projections (POCS) between the tangent plane and the voxel box shrunk
//!   by `wall_eps · h`, then a hard clamp into that box. Such a pivot ends on the shrunk box's
//!   wall, which is how the decoder recognizes a moved pivot from the token alone.
//! - `|c - p| < center_eps · h` (the centre is on the surface): `n` would be undefined, so `p`
//!   moves to `c - s · center_eps · h · n_out` along the outward pseudonormal, which makes the
//!   decoded normal equal to it; the plane shifts by at most `center_eps · h`.
//!
//! Cost: `O(V · t)` for `V` active voxels with `t` triangles each; parallel over voxels, results
//! in voxel order (deterministic).

use glam::{DVec3, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::encode::overlap::{InnerWalls, Overlaps};
use crate::encode::sign::Pseudonormals;
use crate::error::{Error, Result};
use crate::format::PivotRecord;
pub use crate::format::{PlaneRule, SignMode};
use crate::geom::active::{ActiveHits, ActiveVoxels, VoxelFilter};
use crate::geom::closest::PreparedTriangles;
use crate::geom::grid::{Grid, unpack};
use crate::geom::mesh::TriMesh;
use crate::geom::ray_winding::{RayWinding, winding_numbers_at};
use crate::geom::winding::{WindingNumber, WindingTree};

/// How pivots are made feasible and signed. Stored in token files so that decoders know.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PivotOptions {
    /// Distance kept from the voxel walls, as a fraction of `h`.
    pub wall_eps: f64,
    /// Smallest distance of a pivot from its voxel centre, as a fraction of `h`. Below about
    /// `1e-2` the `f32` pivot no longer fixes the normal well (at `r = 1024`, `f32` resolves
    /// `3e-5 h` near the cube's faces).
    pub center_eps: f64,
    /// POCS iterations before the final clamp.
    pub pocs_iterations: u32,
    /// How signs are found. Token files written before this field existed used
    /// [`SignMode::Pseudonormal`], which is what a missing field reads as.
    #[serde(default)]
    pub sign: SignMode,
    /// Which plane a token stands for. Files written before this field existed used
    /// [`PlaneRule::Closest`], which is what a missing field reads as.
    #[serde(default)]
    pub plane: PlaneRule,
}

impl Default for PivotOptions {
    fn default() -> Self {
        PivotOptions {
            wall_eps: 1e-3,
            center_eps: 1e-2,
            pocs_iterations: 8,
            sign: SignMode::Pseudonormal,
            plane: PlaneRule::Closest,
        }
    }
}

impl PivotOptions {
    /// Rejects values that would let pivots leave their voxel.
    pub fn validate(&self) -> Result<()> {
        if PivotRecord::from(*self).is_valid() {
            Ok(())
        } else {
            Err(Error::options(format!("pivot options out of range: {self:?}")))
        }
    }
}

impl From<PivotOptions> for PivotRecord {
    fn from(o: PivotOptions) -> PivotRecord {
        let PivotOptions { wall_eps, center_eps, pocs_iterations, sign, plane } = o;
        PivotRecord { wall_eps, center_eps, pocs_iterations, sign, plane }
    }
}

impl From<PivotRecord> for PivotOptions {
    fn from(r: PivotRecord) -> PivotOptions {
        let PivotRecord { wall_eps, center_eps, pocs_iterations, sign, plane } = r;
        PivotOptions { wall_eps, center_eps, pocs_iterations, sign, plane }
    }
}

/// Counts of what the feasibility rules did. Best value of each: 0.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PivotStats {
    /// Pivots whose closest point was outside the voxel and were moved by POCS + clamp.
    pub moved_outside: usize,
    /// Pivots that were too close to the voxel centre and were pushed along the normal.
    pub moved_off_center: usize,
    /// Voxel signs checked against the winding number because neighbouring planes disagreed.
    pub signs_checked: usize,
    /// Of those, signs the winding number flipped (the pseudonormal was wrong).
    pub signs_flipped: usize,
    /// Tokens dropped because their surface lies inside another part of the mesh, or on an
    /// inner wall of a part that crosses itself ([`crate::encode::overlap`]).
    pub internal_dropped: usize,
}

impl std::ops::AddAssign for PivotStats {
    fn add_assign(&mut self, other: PivotStats) {
        let PivotStats {
            moved_outside,
            moved_off_center,
            signs_checked,
            signs_flipped,
            internal_dropped,
        } = other;
        self.moved_outside += moved_outside;
        self.moved_off_center += moved_off_center;
        self.signs_checked += signs_checked;
        self.signs_flipped += signs_flipped;
        self.internal_dropped += internal_dropped;
    }
}

/// The pivot tokens of one grid, in voxel-key order.
#[derive(Debug, Clone, PartialEq)]
pub struct Pivots {
    /// The grid of the voxels.
    pub grid: Grid,
    /// Packed voxel keys, ascending.
    pub keys: Vec<u64>,
    /// The pivot of each voxel, normalized frame, strictly inside its voxel.
    pub points: Vec<Vec3>,
    /// The sign of each voxel centre: +1 outside, -1 inside.
    pub signs: Vec<i8>,
    /// What feasibility did.
    pub stats: PivotStats,
}

impl Pivots {
    /// Keeps the pivots whose voxel `keep` accepts, in order.
    pub fn retain(&mut self, keep: impl Fn(glam::UVec3) -> bool + Sync) {
        let keep: Vec<bool> = self.keys.par_iter().map(|&k| keep(unpack(k))).collect();
        self.retain_where(&keep);
    }

    /// Keeps the pivots `i` with `keep[i]`, in order.
    fn retain_where(&mut self, keep: &[bool]) {
        let mut k = 0;
        for (i, _) in keep.iter().enumerate().filter(|e| *e.1) {
            self.keys[k] = self.keys[i];
            self.points[k] = self.points[i];
            self.signs[k] = self.signs[i];
            k += 1;
        }
        self.keys.truncate(k);
        self.points.truncate(k);
        self.signs.truncate(k);
    }

    /// Number of pivots.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether there are no pivots.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }
}

/// The pivots of every active voxel of `mesh` (normalized frame), signed as `opts.sign` says:
/// by pseudonormals, repaired where they contradict the neighbouring planes
/// (`repair_signs`), or by the winding number throughout.
pub fn compute_pivots(
    mesh: &TriMesh,
    active: &ActiveVoxels,
    normals: &Pseudonormals,
    opts: &PivotOptions,
) -> Pivots {
    let queries = MeshQueries::new(mesh, normals);
    let hits = ActiveHits::from_active(active, queries.triangles());
    compute_pivots_with(&queries, &hits, Some(active), normals, opts)
}

/// What [`compute_pivots`] builds from the mesh, kept so that several grids of one mesh (the
/// levels of a pyramid) build it once: the prepared triangles, the winding numbers (counted
/// along rays on closed meshes, a tree on the others) and the overlapping parts, each built on
/// first use.
pub struct MeshQueries<'a> {
    mesh: &'a TriMesh,
    /// [`Pseudonormals::closed_and_oriented`], which picks the kind of winding numbers.
    closed_and_oriented: bool,
    tris: std::sync::OnceLock<PreparedTriangles>,
    face_normals: std::sync::OnceLock<Vec<DVec3>>,
    winding: std::sync::OnceLock<Box<dyn WindingNumber + 'a>>,
    overlaps: std::sync::OnceLock<Option<Overlaps>>,
}

impl<'a> MeshQueries<'a> {
    /// The queries of `mesh` (normalized frame), whose pseudonormals are `normals`; each
    /// waits for its first use.
    pub fn new(mesh: &'a TriMesh, normals: &Pseudonormals) -> Self {
        MeshQueries {
            mesh,
            closed_and_oriented: normals.closed_and_oriented(),
            tris: std::sync::OnceLock::new(),
            face_normals: std::sync::OnceLock::new(),
            winding: std::sync::OnceLock::new(),
            overlaps: std::sync::OnceLock::new(),
        }
    }

    /// The prepared triangles of the closest-point searches.
    fn triangles(&self) -> &PreparedTriangles {
        self.tris.get_or_init(|| PreparedTriangles::new(self.mesh))
    }

    /// Every triangle's unit normal in `f64` ([`patch_plane`]'s), zero for a degenerate one:
    /// made once for all the grids whose planes are fitted, not once per voxel of each.
    fn face_normals(&self) -> &[DVec3] {
        self.face_normals.get_or_init(|| {
            (0..self.mesh.triangles.len())
                .into_par_iter()
                .map(|t| face_normal(&self.mesh.corners(t).map(Vec3::as_dvec3)))
                .collect()
        })
    }

    /// Frees the prepared triangles (84 bytes a triangle) once no grid's active voxels are
    /// wanted any more: on an open mesh the winding tree that the sign repair may build next is
    /// the encode's peak of memory. A later search prepares them again.
    pub(crate) fn release_triangles(&mut self) {
        self.tris.take();
    }

    /// The mesh.
    pub fn mesh(&self) -> &'a TriMesh {
        self.mesh
    }

    /// The active voxels of `grid` among those `keep` accepts, with their hits, and with
    /// their triangle lists where the plane rule `plane` reads them ([`PlaneRule::PatchFit`]).
    pub(crate) fn active_voxels(
        &self,
        grid: Grid,
        plane: PlaneRule,
        keep: impl VoxelFilter,
    ) -> (ActiveHits, Option<ActiveVoxels>) {
        match plane {
            PlaneRule::Closest => {
                (ActiveHits::find_where(self.mesh, self.triangles(), grid, keep), None)
            }
            PlaneRule::PatchFit => {
                let active = ActiveVoxels::find_where(self.mesh, grid, keep);
                (ActiveHits::from_active(&active, self.triangles()), Some(active))
            }
        }
    }

    /// The mesh's winding numbers: counted along rays where the mesh is closed and
    /// consistently oriented ([`RayWinding`]: exact; on igea its build takes 8–18 ms, the
    /// tree's 80–110 ms), else the generalized ones of the
    /// [`WindingTree`].
    fn winding(&self) -> &dyn WindingNumber {
        self.winding
            .get_or_init(|| {
                if self.closed_and_oriented {
                    Box::new(RayWinding::new(self.mesh))
                } else {
                    Box::new(WindingTree::build(self.mesh))
                }
            })
            .as_ref()
    }

    /// Whether each of `points` is inside, as [`MeshQueries::winding`] says. Where `alone`
    /// allows it, before the winding numbers are built, on a closed and consistently oriented
    /// mesh, the rays of these points alone are counted ([`winding_numbers_at`]): for the
    /// voxels whose signs are in doubt, without the whole build. Up to one point a triangle,
    /// where its cells are no finer than the build's.
    fn inside_at(&self, points: &[Vec3], alone: bool) -> Vec<bool> {
        let few = points.len() <= self.mesh.triangles.len();
        match self.winding.get() {
            None if alone && self.closed_and_oriented && few => {
                winding_numbers_at(self.mesh, points).into_iter().map(|w| w >= 0.5).collect()
            }
            _ => {
                let winding = self.winding();
                points.par_iter().map(|&q| winding.is_inside(q)).collect()
            }
        }
    }

    fn overlaps(&self) -> Option<&Overlaps> {
        self.overlaps
            .get_or_init(|| {
                let (lo, hi) = self.mesh.bounds();
                // Boxes grown by rounding only: a closest point on a face that another part's
                // box touches must count as in that box.
                Overlaps::find(self.mesh, OVERLAP_MARGIN * (hi - lo).length())
            })
            .as_ref()
    }
}

/// The growth of the parts' boxes in [`Overlaps::find`], as a fraction of the mesh's
/// diagonal: a few `f32` roundings of the closest-point computation.
const OVERLAP_MARGIN: f32 = 1e-5;

/// [`compute_pivots`] with the mesh's queries built by the caller, from the active voxels'
/// hits; [`PlaneRule::PatchFit`] reads the triangle lists `lists` of the same voxels, which
/// [`MeshQueries::active_voxels`] makes for that rule.
pub(crate) fn compute_pivots_with(
    queries: &MeshQueries<'_>,
    active: &ActiveHits,
    lists: Option<&ActiveVoxels>,
    normals: &Pseudonormals,
    opts: &PivotOptions,
) -> Pivots {
    debug_assert!(opts.plane != PlaneRule::PatchFit || lists.is_some(), "fitted planes read lists");
    let mesh = queries.mesh;
    let grid = active.grid;
    let winding = (opts.sign == SignMode::Winding).then(|| queries.winding());
    // Closed inputs only: across an open sheet the winding number is about ±1/2 on both
    // sides, and a test of both sides would drop it (measured at pivot-256 on the shared open
    // meshes: cycloidal's decode lost 99 % of its triangles, p2s 3.2e-3 → 42e-3).
    let overlaps = if winding.is_none() { queries.overlaps() } else { None };
    // Prepared here, not on first use inside the parallel loop: its build is parallel too, and
    // a worker waiting on it could take up a task that waits on it again.
    let whole = overlaps.map(|_| queries.winding());
    let face_normals = match opts.plane {
        PlaneRule::PatchFit => queries.face_normals(),
        PlaneRule::Closest => &[],
    };
    let h = grid.h() as f32;
    let (tokens, mut internal): (Vec<(Vec3, i8, u8)>, Vec<bool>) = (0..active.len())
        .into_par_iter()
        .map_init(ClipBuffers::default, |bufs, v| {
            let hit = active.hits[v];
            let c = grid.cell_center(unpack(active.keys[v])).as_vec3();
            let s = match winding {
                Some(tree) => {
                    if tree.is_inside(c) {
                        -1.0
                    } else {
                        1.0
                    }
                }
                None => normals.sign(c, &hit),
            };
            let closest = || pivot_of(grid, active.keys[v], normals, &hit, s, opts);
            let token = match (opts.plane, lists) {
                (PlaneRule::PatchFit, Some(lists)) => {
                    fitted_pivot(mesh, face_normals, lists, v, s, opts, bufs)
                        .unwrap_or_else(closest)
                }
                _ => closest(),
            };
            let internal = overlaps.zip(whole).is_some_and(|(o, whole)| {
                let lo = grid.vertex_pos(unpack(active.keys[v])).as_vec3();
                hit.triangle != u32::MAX && o.is_internal(whole, hit.triangle, hit.point, lo, h)
            });
            (token, internal)
        })
        .unzip();
    let mut pivots = Pivots {
        grid,
        keys: active.keys.clone(),
        points: tokens.iter().map(|r| r.0).collect(),
        signs: tokens.iter().map(|r| r.1).collect(),
        stats: PivotStats::default(),
    };
    let mut moved: Vec<u8> = tokens.iter().map(|r| r.2).collect();
    // Freed before the sign repair, which may build the winding tree of an open mesh: the peak
    // of its encode.
    drop(tokens);
    if winding.is_none() {
        let flipped = repair_signs(queries, active, normals, opts, &mut pivots, &mut moved);
        mark_inner_walls(queries, active, normals, &flipped, &mut internal);
    }
    // Dropped after the sign repair, which reads the planes of every active voxel.
    pivots.stats.internal_dropped = internal.iter().filter(|&&i| i).count();
    if pivots.stats.internal_dropped > 0 {
        let keep: Vec<bool> = internal.iter().map(|&i| !i).collect();
        pivots.retain_where(&keep);
        moved = moved.iter().zip(&keep).filter(|e| *e.1).map(|e| *e.0).collect();
    }
    for &m in &moved {
        pivots.stats.moved_outside += usize::from(m & MOVED_OUTSIDE != 0);
        pivots.stats.moved_off_center += usize::from(m & MOVED_OFF_CENTER != 0);
    }
    pivots
}

/// The token of the voxel of key `key` from its closest-point `hit` and sign `s`.
fn pivot_of(
    grid: Grid,
    key: u64,
    normals: &Pseudonormals,
    hit: &crate::geom::closest::Hit,
    s: f32,
    opts: &PivotOptions,
) -> (Vec3, i8, u8) {
    let idx = unpack(key);
    let c = grid.cell_center(idx);
    let n_out = normals.normal(hit).as_dvec3();
    let (p, moved) =
        feasible_pivot(c, hit.point.as_dvec3(), s, n_out, grid.vertex_pos(idx), grid.h(), opts);
    (p.as_vec3(), if s < 0.0 { -1 } else { 1 }, moved)
}

/// [`PlaneRule::PatchFit`] fits a plane only where the patch's mean unit normal is at least this
/// long (1 for a flat patch): across a sharp edge or a thin part one plane fits no side, and
/// the closest point's plane is kept.
pub(crate) const PATCH_COHERENCE: f64 = 0.5;

/// [`patch_plane`] leaves out the part of the patch within this fraction of `h` of the voxel's
/// walls. A face lying on a wall, or within rounding of one (common on CAD meshes, whose faces
/// meet the grid planes), belongs to the patches of both voxels and pulls the plane of the one
/// it only touches. Measured on ADIS16480's pyramid-512: p2s 0.0220 without, 0.0157 with it (1/16 did as
/// well there but worse on igea, 1/64 and less did worse on ADIS16480).
pub(crate) const PATCH_INSET: f64 = 1.0 / 32.0;

/// [`patch_plane`] weighs the patch outside the voxel's core (its inner half, `[h/4, 3h/4]³`)
/// by this much against the core. Lifted to `r_max`, a coarse voxel's own plane is the field
/// alone in its core, while nearer the walls the field averages it with its neighbours', so
/// its plane should fit the core first. Measured on pyramid-512, against the unweighted fit
/// inset by 1/16: p2s spot 0.0273 → 0.0267, rocker-arm 0.0442 → 0.0428, igea 0.0349 → 0.0340
/// (weight 0.5, with the 1/16 inset: 0.0269, 0.0432, 0.0350).
pub(crate) const PATCH_RIM_WEIGHT: f64 = 0.3;

/// The token of active voxel `v` (sign `s`) for the plane that fits its surface patch
/// ([`PlaneRule::PatchFit`]), or `None` where the rule falls back to the closest point;
/// `face_normals` are the mesh's triangles' ([`face_normal`]).
fn fitted_pivot(
    mesh: &TriMesh,
    face_normals: &[DVec3],
    active: &ActiveVoxels,
    v: usize,
    s: f32,
    opts: &PivotOptions,
    bufs: &mut ClipBuffers,
) -> Option<(Vec3, i8, u8)> {
    let grid = active.grid;
    let idx = unpack(active.keys[v]);
    let (lo, h) = (grid.vertex_pos(idx), grid.h());
    let (q, n) = patch_plane(mesh, face_normals, active.triangles_of(v), lo, h, bufs)?;
    let c = grid.cell_center(idx);
    let side = (c - q).dot(n);
    // The centre must lie clearly on the side its sign says, or the decoded normal flips.
    if side * f64::from(s) < opts.center_eps * h {
        return None;
    }
    let p = c - side * n;
    let (box_lo, box_hi) = (lo + opts.wall_eps * h, lo + (1.0 - opts.wall_eps) * h);
    let inside = p.cmpgt(box_lo).all() && p.cmplt(box_hi).all();
    // The decoder tells moved pivots by a coordinate on the shrunk box's wall or a distance of
    // exactly `center_eps · h`; a fitted pivot must not look moved.
    let near_wall = |x: f64, l: f64, hgh: f64| {
        (x - l).abs() < 0.5 * opts.wall_eps * h || (x - hgh).abs() < 0.5 * opts.wall_eps * h
    };
    let looks_moved = (0..3).any(|a| near_wall(p[a], box_lo[a], box_hi[a]))
        || (side.abs() - opts.center_eps * h).abs() <= 0.1 * opts.center_eps * h;
    (inside && !looks_moved).then(|| (p.as_vec3(), if s < 0.0 { -1 } else { 1 }, 0))
}

/// The plane fitted to the part of the triangles `tris` of `mesh` inside the voxel
/// `[lo, lo + h]³`, [`PATCH_INSET`] away from its walls: its weighted area centroid and its
/// weighted mean unit normal, normalized, the part outside the voxel's core weighing
/// [`PATCH_RIM_WEIGHT`]; `None` when the patch has no area or its normals spread (mean normal
/// shorter than [`PATCH_COHERENCE`]). Each triangle is clipped to the boxes
/// (Sutherland–Hodgman). `face_normals` holds every triangle's [`face_normal`].
pub(crate) fn patch_plane(
    mesh: &TriMesh,
    face_normals: &[DVec3],
    tris: &[u32],
    lo: DVec3,
    h: f64,
    bufs: &mut ClipBuffers,
) -> Option<(DVec3, DVec3)> {
    let inset = PATCH_INSET * h;
    let (core_lo, core_hi) = (lo + 0.25 * h, lo + 0.75 * h);
    let mut whole = Moments::default();
    let mut core = Moments::default();
    let ClipBuffers { inset: inset_bufs, core: core_bufs } = bufs;
    for &t in tris {
        let n = face_normals[t as usize];
        if n == DVec3::ZERO {
            continue;
        }
        let corners = mesh.corners(t as usize).map(Vec3::as_dvec3);
        // Most triangles of a fine mesh lie wholly inside a coarse voxel: no clipping then.
        let (box_lo, box_hi) = (lo + inset, lo + (h - inset));
        let poly: &[DVec3] = if within(&corners, box_lo, box_hi) {
            &corners
        } else {
            clip_to_box(&corners, box_lo, box_hi, inset_bufs)
        };
        let Some((min, max)) = bounds(poly) else {
            continue;
        };
        whole.add(poly, n);
        if min.cmpge(core_lo).all() && max.cmple(core_hi).all() {
            core.add(poly, n);
        } else if min.cmple(core_hi).all() && max.cmpge(core_lo).all() {
            core.add(clip_to_box(poly, core_lo, core_hi, core_bufs), n);
        }
    }
    let w = PATCH_RIM_WEIGHT;
    let area = w * whole.area + (1.0 - w) * core.area;
    let centroid = w * whole.centroid + (1.0 - w) * core.centroid;
    let normal = w * whole.normal + (1.0 - w) * core.normal;
    if area.is_nan() || area <= 0.0 {
        return None;
    }
    let mean = normal / area;
    (mean.length() >= PATCH_COHERENCE).then(|| (centroid / area, mean.normalize()))
}

/// The unit normal of the triangle `corners`, zero where it has no area.
fn face_normal(corners: &[DVec3; 3]) -> DVec3 {
    (corners[1] - corners[0]).cross(corners[2] - corners[0]).normalize_or_zero()
}

/// Area, area-weighted centroid sum and area-weighted unit-normal sum of polygons.
#[derive(Default)]
struct Moments {
    area: f64,
    centroid: DVec3,
    normal: DVec3,
}

impl Moments {
    /// Adds the convex polygon `poly` (fanned into triangles) of unit normal `n`.
    fn add(&mut self, poly: &[DVec3], n: DVec3) {
        for k in 1..poly.len().saturating_sub(1) {
            let (a, b, c) = (poly[0], poly[k], poly[k + 1]);
            let w = 0.5 * (b - a).cross(c - a).length();
            self.area += w;
            self.centroid += w * (a + b + c) / 3.0;
            self.normal += w * n;
        }
    }
}

/// Whether every point of `poly` lies in the box `[lo, hi]`.
fn within(poly: &[DVec3], lo: DVec3, hi: DVec3) -> bool {
    poly.iter().all(|p| p.cmpge(lo).all() && p.cmple(hi).all())
}

/// A convex polygon of [`clip_to_box`].
type Polygon = Vec<DVec3>;

/// [`patch_plane`]'s buffer pairs, for the clip to the inset box and the clip of its piece to
/// the core: made once per run of voxels that rayon hands a thread (`map_init`) and reused, so
/// that no voxel allocates and no polygon is returned by value. Plain vectors: a `SmallVec` on
/// the stack of each voxel paid for telling its inline storage from the heap at every vertex
/// pushed (igea pyramid-512, one thread: 11.57 G → 11.44 G instructions; its pivots stage
/// 0.305 → 0.265 s on two). A triangle clipped to a box has at most 3 + 6 vertices, that
/// polygon clipped to a second box 9 + 6, unless rounding makes it a little concave; beyond
/// that a buffer grows once.
pub(crate) struct ClipBuffers {
    inset: [Polygon; 2],
    core: [Polygon; 2],
}

impl Default for ClipBuffers {
    fn default() -> Self {
        let buf = || Vec::with_capacity(16);
        ClipBuffers { inset: [buf(), buf()], core: [buf(), buf()] }
    }
}

/// The convex polygon `poly` clipped to the box `[lo, hi]` (Sutherland–Hodgman, one axis-aligned
/// half-space at a time; a half-space holding every vertex is skipped, which changes nothing,
/// and one holding none ends it: nothing is left). The result is `poly` itself where no
/// half-space cuts it, else one of the buffers `bufs`.
///
/// Whether a half-space holds all or none of the vertices is read from the polygon's bounds,
/// kept up to date after each cut: most half-spaces cut nothing, and most pieces need no
/// vertex-by-vertex test at all.
fn clip_to_box<'a>(
    poly: &'a [DVec3],
    lo: DVec3,
    hi: DVec3,
    bufs: &'a mut [Polygon; 2],
) -> &'a [DVec3] {
    let coord = |p: &DVec3, axis: usize| AsRef::<[f64; 3]>::as_ref(p)[axis];
    let Some((mut min, mut max)) = bounds(poly) else {
        return poly;
    };
    // The two buffers taken in turn: a step writes the other one, no polygon is moved, and
    // the input is read in place until a half-space cuts it.
    let mut at = None;
    for axis in 0..3 {
        for (bound, keep_below) in [(lo[axis], false), (hi[axis], true)] {
            let (least, most) = (coord(&min, axis), coord(&max, axis));
            let (all, none) = if keep_below {
                (most <= bound, least > bound)
            } else {
                (least >= bound, most < bound)
            };
            if all {
                continue;
            }
            if none {
                return &[];
            }
            // `x ≥ bound` is `−x ≤ −bound`, exactly: one test for both sides, and no branch
            // on the side per vertex.
            let side = if keep_below { 1.0 } else { -1.0 };
            let limit = side * bound;
            let inside = |p: &DVec3| side * coord(p, axis) <= limit;
            let [first, second] = &mut *bufs;
            let (cur, next): (&[DVec3], &mut Polygon) = match at {
                None => (poly, first),
                Some(0) => (first, second),
                Some(_) => (second, first),
            };
            next.clear();
            let mut ia = inside(&cur[0]);
            for (i, a) in cur.iter().enumerate() {
                let b = if i + 1 == cur.len() { &cur[0] } else { &cur[i + 1] };
                let ib = inside(b);
                if ia {
                    next.push(*a);
                }
                if ia != ib {
                    let t = (bound - coord(a, axis)) / (coord(b, axis) - coord(a, axis));
                    next.push(*a + t * (*b - *a));
                }
                ia = ib;
            }
            (min, max) = bounds(next).unwrap_or((min, max));
            at = Some(usize::from(at == Some(0)));
        }
    }
    match at {
        None => poly,
        Some(k) => &bufs[k],
    }
}

/// The corners of the box that holds `points`, `None` for no points.
fn bounds(points: &[DVec3]) -> Option<(DVec3, DVec3)> {
    let first = *points.first()?;
    Some(points[1..].iter().fold((first, first), |(a, b), &p| (a.min(p), b.max(p))))
}

/// A neighbour's plane must predict a voxel centre's sign wrongly by more than this (fraction
/// of `h`) for the pair to be checked against the winding number. Sharp edges and thin parts
/// trip it too; that only costs winding-number queries, which then agree.
const SIGN_DISAGREEMENT: f64 = 0.5;

/// Repairs signs that the pseudonormal got wrong (SPEC §2): where a mesh self-intersects or
/// folds, the pseudonormal of the nearest feature can face the wrong way, and one wrong sign
/// breaks the decoded surface around it. Face-neighbouring voxels whose planes contradict
/// each other's signs are checked against the winding number ([`MeshQueries`]' rays or tree);
/// every voxel whose sign flips has its 26 neighbours checked too, until nothing flips. The
/// winding numbers are only prepared when some pair disagrees. Counts go to [`PivotStats`];
/// returns the voxels whose signs flipped.
fn repair_signs(
    queries: &MeshQueries<'_>,
    active: &ActiveHits,
    normals: &Pseudonormals,
    opts: &PivotOptions,
    pivots: &mut Pivots,
    moved: &mut [u8],
) -> Vec<u32> {
    let grid = active.grid;
    let h = grid.h();
    let res = grid.res() as i32;
    // A voxel's plane as the test reads it: its centre, its pivot, the axis from the pivot to
    // the centre and its sign; made once per voxel, not once per pair and direction.
    type Plane = (DVec3, DVec3, DVec3, f64);
    let plane = |v: usize| -> Plane {
        let c = grid.cell_center(unpack(pivots.keys[v]));
        let p = pivots.points[v].as_dvec3();
        (c, p, c - p, f64::from(pivots.signs[v]))
    };
    // Whether the plane of `v` calls the centre of `w` wrongly: its value there,
    // `s_v (c_w − p_v)·(c_v − p_v) / |c_v − p_v|`, is of the other sign than `w`'s and farther
    // than the threshold from zero; compared times `|c_v − p_v|`, without a root or a division
    // (a pivot on its centre has no plane, and contradicts nothing).
    let limit_sq = (SIGN_DISAGREEMENT * h).powi(2);
    let contradicts = |(_, p, axis, s): Plane, (c_w, .., s_w): Plane| {
        let value = s * (c_w - p).dot(axis);
        value * s_w < 0.0 && value * value > limit_sq * axis.length_squared()
    };
    // Each face-neighbouring pair is looked up once, from its lower voxel, and checked both
    // ways; the +z neighbour, when active, is the next key.
    let mut suspects: Vec<u32> = (0..active.len())
        .into_par_iter()
        .flat_map_iter(|v| {
            let idx = unpack(active.keys[v]);
            let next_z =
                (v + 1 < active.len() && active.keys[v + 1] == active.keys[v] + 1).then_some(v + 1);
            let up = |a: glam::UVec3| {
                let m = idx + a;
                (m.max_element() < res as u32).then(|| active.find_cell(m)).flatten()
            };
            let pv = plane(v);
            [next_z, up(glam::UVec3::Y), up(glam::UVec3::X)]
                .into_iter()
                .flatten()
                .filter(move |&w| {
                    let pw = plane(w);
                    contradicts(pv, pw) || contradicts(pw, pv)
                })
                .map(move |w| [v as u32, w as u32])
        })
        .flatten()
        .collect();
    let mut flipped = Vec::new();
    if suspects.is_empty() {
        return flipped;
    }
    let mut checked = vec![false; active.len()];
    let centre = |v: u32| grid.cell_center(unpack(active.keys[v as usize])).as_vec3();
    let mut first = true;
    while !suspects.is_empty() {
        suspects.sort_unstable();
        suspects.dedup();
        suspects.retain(|&v| !std::mem::replace(&mut checked[v as usize], true));
        pivots.stats.signs_checked += suspects.len();
        // Later rounds follow flips, after which the inner walls need the whole winding
        // numbers anyway; counting rays for each round's few points could repeat without end.
        let centres: Vec<Vec3> = suspects.iter().map(|&v| centre(v)).collect();
        let inside = queries.inside_at(&centres, std::mem::take(&mut first));
        let flips: Vec<(u32, (Vec3, i8, u8))> = suspects
            .par_iter()
            .zip(&inside)
            .filter_map(|(&v, &inside)| {
                let v = v as usize;
                let s: f32 = if inside { -1.0 } else { 1.0 };
                if s as i8 == pivots.signs[v] {
                    return None;
                }
                let hit = &active.hits[v];
                Some((v as u32, pivot_of(grid, active.keys[v], normals, hit, s, opts)))
            })
            .collect();
        pivots.stats.signs_flipped += flips.len();
        let mut next = Vec::new();
        for &(v, (p, s, m)) in &flips {
            flipped.push(v);
            let v = v as usize;
            pivots.points[v] = p;
            pivots.signs[v] = s;
            moved[v] = m;
            let idx = unpack(active.keys[v]).as_ivec3();
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let m = idx + glam::IVec3::new(dx, dy, dz);
                        if m.min_element() >= 0
                            && m.max_element() < res
                            && let Some(w) = active.find_cell(m.as_uvec3())
                        {
                            next.push(w as u32);
                        }
                    }
                }
            }
        }
        suspects = next;
    }
    flipped
}

/// Marks the tokens on the inner walls of a mesh that crosses itself ([`InnerWalls`]). On one
/// side of such a wall the pseudonormal calls inside centres outside, and the sign repair
/// flips them (`flipped`); the walls are flooded from the triangles of those voxels' closest
/// points, and every token on them is tested. A mesh whose signs all stood is untouched.
///
/// Cost: nothing without flips; else the flood, and a pass over the tokens.
fn mark_inner_walls(
    queries: &MeshQueries<'_>,
    active: &ActiveHits,
    normals: &Pseudonormals,
    flipped: &[u32],
    internal: &mut [bool],
) {
    if flipped.is_empty() {
        return;
    }
    let mut seeds: Vec<u32> = flipped
        .iter()
        .map(|&v| active.hits[v as usize].triangle)
        .filter(|&t| t != u32::MAX)
        .collect();
    seeds.sort_unstable();
    seeds.dedup();
    let tree = queries.winding();
    let walls = InnerWalls::find(queries.mesh, tree, normals, &seeds);
    let grid = active.grid;
    let h = grid.h() as f32;
    let on_walls: Vec<usize> = (0..active.len())
        .into_par_iter()
        .filter(|&v| {
            let hit = &active.hits[v];
            !internal[v] && hit.triangle != u32::MAX && {
                let lo = grid.vertex_pos(unpack(active.keys[v])).as_vec3();
                walls.holds(tree, hit.triangle, hit.point, normals.normal(hit), lo, h)
            }
        })
        .collect();
    for v in on_walls {
        internal[v] = true;
    }
}

const MOVED_OUTSIDE: u8 = 1;
const MOVED_OFF_CENTER: u8 = 2;

/// Applies the feasibility rules to closest point `p0` of voxel centre `c` (voxel min corner
/// `lo`, size `h`, sign `s`, outward normal `n_out` of the feature `p0` lies on).
/// Returns the pivot and which rules moved it.
pub fn feasible_pivot(
    c: DVec3,
    p0: DVec3,
    s: f32,
    n_out: DVec3,
    lo: DVec3,
    h: f64,
    opts: &PivotOptions,
) -> (DVec3, u8) {
    let box_lo = lo + opts.wall_eps * h;
    let box_hi = lo + (1.0 - opts.wall_eps) * h;
    let inside = p0.cmpge(box_lo).all() && p0.cmple(box_hi).all();
    let mut moved = 0;
    let n_out = n_out.try_normalize().unwrap_or(DVec3::Z);
    let mut p = p0;
    if !inside {
        moved |= MOVED_OUTSIDE;
        let tangent = (c - p0).try_normalize().filter(|_| (c - p0).length() > 1e-9 * h);
        let n = tangent.unwrap_or(n_out);
        for _ in 0..opts.pocs_iterations {
            p = p.clamp(box_lo, box_hi);
            p -= (p - p0).dot(n) * n;
        }
        p = p.clamp(box_lo, box_hi);
    }
    if (c - p).length() < opts.center_eps * h {
        moved |= MOVED_OFF_CENTER;
        let s = f64::from(s.signum());
        p = c - s * opts.center_eps * h * n_out;
    }
    (p, moved)
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: f64 = 1.0 / 256.0;

    #[test]
    fn inside_points_stay_and_outside_points_land_on_the_shrunk_wall() {
        let opts = PivotOptions::default();
        let lo = DVec3::splat(0.1);
        let c = lo + 0.5 * H;
        let p0 = c + DVec3::new(0.2, -0.1, 0.3) * H;
        assert_eq!(feasible_pivot(c, p0, 1.0, DVec3::X, lo, H, &opts), (p0, 0));

        let far = c + DVec3::new(0.9, 0.1, 0.0) * H;
        let (p, moved) = feasible_pivot(c, far, 1.0, DVec3::X, lo, H, &opts);
        assert_eq!(moved, MOVED_OUTSIDE);
        assert!((p.x - (lo.x + (1.0 - opts.wall_eps) * H)).abs() < 1e-15);
        assert!(p.cmpgt(lo).all() && p.cmplt(lo + H).all());
    }

    #[test]
    fn a_centre_on_the_surface_decodes_the_surface_normal() {
        let opts = PivotOptions::default();
        let lo = DVec3::ZERO;
        let c = lo + 0.5 * H;
        let n_out = DVec3::new(1.0, 2.0, 2.0) / 3.0;
        for s in [1.0f32, -1.0] {
            let (p, moved) = feasible_pivot(c, c, s, n_out, lo, H, &opts);
            assert_eq!(moved, MOVED_OFF_CENTER);
            let decoded = f64::from(s) * (c - p).normalize();
            assert!((decoded - n_out).length() < 1e-12);
        }
    }

    fn area(poly: &[DVec3]) -> f64 {
        let mut m = Moments::default();
        m.add(poly, DVec3::Z);
        m.area
    }

    /// The 27 boxes of a 3×3×3 grid partition the space around a triangle: its clipped pieces
    /// lie in their boxes and their areas add up to the triangle's.
    #[test]
    fn clipped_pieces_of_a_triangle_stay_in_their_boxes_and_add_up_to_it() {
        const WALLS: [f64; 4] = [-9.0, 1.0, 2.0, 9.0];
        let tris = [
            [DVec3::new(0.1, 0.2, 0.3), DVec3::new(2.7, 0.9, 1.4), DVec3::new(1.2, 2.8, 2.5)],
            [DVec3::new(1.2, 1.3, 1.1), DVec3::new(1.8, 1.4, 1.6), DVec3::new(1.5, 1.9, 1.2)],
            [DVec3::new(-0.5, 1.5, 1.5), DVec3::new(3.5, 1.5, 1.5), DVec3::new(1.5, 3.5, 1.5)],
        ];
        for tri in tris {
            let mut sum = 0.0;
            for b in 0..27 {
                let cell = [b / 9, b / 3 % 3, b % 3];
                let lo = DVec3::from_array(cell.map(|i| WALLS[i]));
                let hi = DVec3::from_array(cell.map(|i| WALLS[i + 1]));
                let piece = clip_to_box(&tri, lo, hi, &mut Default::default()).to_vec();
                let eps = 1e-12;
                assert!(piece.iter().all(|p| p.cmpge(lo - eps).all() && p.cmple(hi + eps).all()));
                sum += area(&piece);
            }
            assert!((sum - area(&tri)).abs() < 1e-12 * area(&tri), "{sum} vs {}", area(&tri));
        }
    }

    /// [`clip_to_box`] reads whether a half-space keeps all or none of a polygon from its
    /// bounds; the plain Sutherland–Hodgman loop that tests every vertex of every half-space
    /// gives the same polygons, bit for bit, on triangles whose corners lie on the walls, on
    /// both sides of them or on one side.
    #[test]
    fn clipping_by_bounds_equals_clipping_vertex_by_vertex() {
        use crate::geom::closest::test_meshes::rng;
        use rand::Rng;

        fn by_vertices(poly: &[DVec3], lo: DVec3, hi: DVec3) -> Vec<DVec3> {
            let mut cur = poly.to_vec();
            for axis in 0..3 {
                for (bound, below) in [(lo[axis], false), (hi[axis], true)] {
                    let inside = |p: DVec3| if below { p[axis] <= bound } else { p[axis] >= bound };
                    let kept = cur.iter().filter(|&&p| inside(p)).count();
                    if kept == cur.len() {
                        continue;
                    }
                    if kept == 0 {
                        return Vec::new();
                    }
                    let mut next = Vec::new();
                    for (i, &a) in cur.iter().enumerate() {
                        let b = cur[(i + 1) % cur.len()];
                        if inside(a) {
                            next.push(a);
                        }
                        if inside(a) != inside(b) {
                            let t = (bound - a[axis]) / (b[axis] - a[axis]);
                            next.push(a + t * (b - a));
                        }
                    }
                    cur = next;
                }
            }
            cur
        }

        let mut r = rng(11);
        let (lo, hi) = (DVec3::splat(1.0), DVec3::splat(2.0));
        // Coordinates from a few values on and beside the walls, and from anywhere around.
        let grid = [0.5, 1.0, 1.25, 1.5, 2.0, 2.5];
        let mut cut = 0;
        for k in 0..20_000 {
            let tri: [DVec3; 3] = std::array::from_fn(|_| {
                DVec3::from_array(std::array::from_fn(|_| {
                    if k % 2 == 0 {
                        grid[r.random_range(0..grid.len())]
                    } else {
                        r.random_range(0.4..2.6)
                    }
                }))
            });
            let mut bufs = Default::default();
            let fast = clip_to_box(&tri, lo, hi, &mut bufs).to_vec();
            let plain = by_vertices(&tri, lo, hi);
            assert_eq!(fast, plain, "triangle {tri:?}");
            cut += usize::from(!plain.is_empty() && plain.len() != 3);
            // The second clip of `patch_plane`: a piece clipped again to an inner box.
            let (core_lo, core_hi) = (DVec3::splat(1.25), DVec3::splat(1.75));
            let mut inner = Default::default();
            assert_eq!(
                clip_to_box(&fast, core_lo, core_hi, &mut inner).to_vec(),
                by_vertices(&plain, core_lo, core_hi)
            );
        }
        assert!(cut > 5_000, "only {cut} triangles were cut");
    }

    /// Triangles of one plane give that plane back, whatever the box cuts off.
    #[test]
    fn a_planar_patch_gives_its_plane() {
        let n = DVec3::new(1.0, 2.0, 2.0) / 3.0;
        let (u, v) = n.any_orthonormal_pair();
        let origin = DVec3::splat(0.5);
        let at = |a: f64, b: f64| (origin + a * u + b * v).as_vec3();
        let positions = vec![at(-0.9, -0.9), at(0.9, -0.8), at(0.8, 0.9), at(-0.8, 0.7)];
        let mesh = TriMesh::new(positions, vec![[0, 1, 2], [0, 2, 3]]).expect("mesh");
        let normals = [0, 1].map(|t| face_normal(&mesh.corners(t).map(Vec3::as_dvec3)));
        let (q, m) =
            patch_plane(&mesh, &normals, &[0, 1], DVec3::splat(0.3), 0.4, &mut Default::default())
                .expect("a plane");
        let q0 = mesh.positions[0].as_dvec3();
        assert!((m - n).length() < 1e-6, "{m} vs {n}");
        assert!((q - q0).dot(n).abs() < 1e-6);
        assert!(q.cmpgt(DVec3::splat(0.3)).all() && q.cmplt(DVec3::splat(0.7)).all());
    }

    /// The sign repair's suspects counted alone give the pivots that the whole winding
    /// numbers give, on real closed meshes at resolutions where planes disagree.
    #[test]
    fn suspects_counted_alone_repair_as_the_whole_winding_numbers() {
        use crate::geom::normalize::{DEFAULT_MARGIN, Normalization};
        let mut checked = 0;
        for (name, format) in
            [("spot.obj", crate::io::MeshFormat::Obj), ("fandisk.obj", crate::io::MeshFormat::Obj)]
        {
            let bytes = crate::io::tests::mesh_bytes(name);
            let (mesh, _) =
                crate::io::read_mesh_bytes(&bytes, format).expect("mesh").clean().expect("clean");
            let unit = Normalization::fit(&mesh, DEFAULT_MARGIN).expect("fit").apply(&mesh);
            let normals = Pseudonormals::new(&unit);
            assert!(normals.closed_and_oriented(), "{name}");
            for res in [64, 128, 256] {
                let grid = Grid::new(res).expect("grid");
                let opts = PivotOptions::default();
                let alone = MeshQueries::new(&unit, &normals);
                let (active, lists) = alone.active_voxels(grid, opts.plane, |_| true);
                let got = compute_pivots_with(&alone, &active, lists.as_ref(), &normals, &opts);
                let whole = MeshQueries::new(&unit, &normals);
                whole.winding();
                let want = compute_pivots_with(&whole, &active, lists.as_ref(), &normals, &opts);
                assert_eq!(got, want, "{name} at {res}");
                // Without flips nothing but the suspects' rays was counted.
                if got.stats.signs_flipped == 0 {
                    assert!(alone.winding.get().is_none(), "{name} at {res}");
                }
                checked += got.stats.signs_checked;
            }
        }
        assert!(checked > 0, "no suspects");
    }
}
