//! Ambiguity diagnostics (paper appendix A, SPEC §2): active voxels → per-voxel flags saying
//! where one plane per voxel cannot describe the surface.
//!
//! A pivot token stands for one plane, so it is faithful only where the surface inside its voxel
//! is a single, nearly flat sheet. Each active voxel is probed at an `n × n × n` lattice of
//! sub-voxel points (offsets `(i + ½) h / n` from its minimum corner); each probe's closest
//! surface point and the normal of the triangle it lands on are queried. The voxel is
//! - **TopoC** (topologically complex: several sheets, a sharp edge, a thin part) when two probes'
//!   triangle normals have `n_a · n_b <` [`DiagnosticOptions::normal_consistency`] (0.9, about 25°);
//! - **HighCurv** when the probes' closest points deviate from their least-squares plane by more
//!   than [`DiagnosticOptions::planarity`] `· h` (5 % of the voxel).
//!
//! Choices the paper leaves open, made here: the plane is the least-squares (PCA) plane through
//! the closest points' centroid, the eigenvector of the smallest eigenvalue of their covariance
//! (cyclic Jacobi in `f64`); its largest deviation is at least the minimax deviation, so a voxel
//! within tolerance of it is within tolerance of some plane. Points on one line or one point are
//! planar. Zero-area triangles (zero normal) take no part in the normal test. The normal of a hit
//! on an edge or a corner is that of the triangle the query returns (the smallest index), which
//! is what "the triangle normal" of a closest point means on a mesh.
//!
//! Frame: normalized cube; `h = 1/r`. Input: the mesh, its [`ActiveVoxels`] on a grid, its
//! [`MeshBvh`] and [`Pseudonormals`] (for the face normals). Output: one [`VoxelFlags`] per active
//! voxel, in key order, and counts and shares in [`AmbiguityStats`].
//!
//! Cost: `n³` closest-point queries per active voxel, each capped at the voxel diagonal (a probe
//! of an active voxel has a triangle of that voxel within `h√3`), plus `O(n⁶)` dot products.
//! Parallel (rayon) over probes and voxels; every voxel's flags depend on that voxel alone, so
//! the output does not depend on the thread count.

use glam::{DMat3, DVec3, Vec3};
use rayon::prelude::*;
use serde::Serialize;

use crate::encode::sign::Pseudonormals;
use crate::error::{Error, Result};
use crate::geom::active::ActiveVoxels;
use crate::geom::closest::MeshBvh;
use crate::geom::grid::{Grid, unpack};
use crate::geom::mesh::TriMesh;

/// Voxels probed per batch: bounds the memory of the probe and hit buffers (about 1.5 KiB per
/// voxel at 27 probes) while keeping each batch large enough to spread over the threads.
const VOXELS_PER_BATCH: usize = 1 << 15;

/// Jacobi sweeps of the 3×3 eigen solver: each sweep squares the off-diagonal error, so 8 reach
/// `f64` precision from any start; most matrices stop after 3–4.
const JACOBI_SWEEPS: usize = 8;

/// What to probe and which thresholds to apply.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DiagnosticOptions {
    /// Probes per axis: `n³` probes per voxel at offsets `(i + ½) h / n` (`n = 3` includes the
    /// voxel centre, whose closest point is the pivot). `1..=8`.
    pub probes_per_axis: u32,
    /// TopoC when two probes' unit triangle normals have a dot product below this (paper: 0.9).
    pub normal_consistency: f32,
    /// HighCurv when a probe's closest point lies farther than this many voxel sizes from the
    /// least-squares plane of all of them (paper: 0.05).
    pub planarity: f64,
}

impl Default for DiagnosticOptions {
    fn default() -> Self {
        DiagnosticOptions { probes_per_axis: 3, normal_consistency: 0.9, planarity: 0.05 }
    }
}

impl DiagnosticOptions {
    /// Checks `1 <= probes_per_axis <= 8`, `normal_consistency` in `[-1, 1]` and a positive,
    /// finite `planarity`.
    pub fn validate(&self) -> Result<()> {
        if !(1..=8).contains(&self.probes_per_axis) {
            return Err(Error::options(format!(
                "probes per axis must be in 1..=8, got {}",
                self.probes_per_axis
            )));
        }
        if !(-1.0..=1.0).contains(&self.normal_consistency) {
            return Err(Error::options(format!(
                "normal consistency {} is not in [-1, 1]",
                self.normal_consistency
            )));
        }
        if !(self.planarity.is_finite() && self.planarity > 0.0) {
            return Err(Error::options(format!("planarity {} is not positive", self.planarity)));
        }
        Ok(())
    }
}

/// The diagnosis of one voxel, as bits.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
pub struct VoxelFlags(u8);

impl VoxelFlags {
    const TOPO_C: u8 = 1;
    const HIGH_CURV: u8 = 2;

    /// Two probes' triangle normals disagree by more than the consistency threshold.
    pub fn topo_c(self) -> bool {
        self.0 & Self::TOPO_C != 0
    }

    /// The probes' closest points do not lie on one plane within the tolerance.
    pub fn high_curv(self) -> bool {
        self.0 & Self::HIGH_CURV != 0
    }

    /// Either flag.
    pub fn any(self) -> bool {
        self.0 != 0
    }
}

/// Counts and shares of flagged voxels at one resolution. Best value of every count and
/// share: 0.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct AmbiguityStats {
    /// Grid resolution.
    pub res: u32,
    /// Active voxels (the tokens of `pivot-res`).
    pub active_voxels: usize,
    /// TopoC voxels.
    pub topo_c: usize,
    /// HighCurv voxels.
    pub high_curv: usize,
    /// Voxels with either flag.
    pub any: usize,
    /// `topo_c / active_voxels`, in `[0, 1]`.
    pub topo_c_share: f64,
    /// `high_curv / active_voxels`, in `[0, 1]`.
    pub high_curv_share: f64,
    /// `any / active_voxels`, in `[0, 1]`.
    pub any_share: f64,
}

impl AmbiguityStats {
    /// The counts of `flags` (one per active voxel of a grid of resolution `res`); shares are 0
    /// when there are no voxels.
    pub fn of(res: u32, flags: &[VoxelFlags]) -> AmbiguityStats {
        let count = |f: fn(VoxelFlags) -> bool| flags.iter().filter(|&&v| f(v)).count();
        let (topo_c, high_curv, any) =
            (count(VoxelFlags::topo_c), count(VoxelFlags::high_curv), count(VoxelFlags::any));
        let share = |c: usize| if flags.is_empty() { 0.0 } else { c as f64 / flags.len() as f64 };
        AmbiguityStats {
            res,
            active_voxels: flags.len(),
            topo_c,
            high_curv,
            any,
            topo_c_share: share(topo_c),
            high_curv_share: share(high_curv),
            any_share: share(any),
        }
    }
}

/// The flags of every active voxel of `active` (keys order) for `mesh` (normalized frame), with
/// `bvh` and `normals` built from the same mesh.
///
/// Fails for invalid options. Cost: see the module docs.
pub fn ambiguity(
    mesh: &TriMesh,
    active: &ActiveVoxels,
    bvh: &MeshBvh,
    normals: &Pseudonormals,
    opts: &DiagnosticOptions,
) -> Result<Vec<VoxelFlags>> {
    opts.validate()?;
    debug_assert_eq!(bvh.len(), mesh.triangles.len(), "bvh and mesh must match");
    let grid = active.grid;
    let h = grid.h();
    let n = opts.probes_per_axis;
    let offsets: Vec<DVec3> = (0..n * n * n)
        .map(|p| {
            let ijk = DVec3::new(f64::from(p % n), f64::from((p / n) % n), f64::from(p / (n * n)));
            (ijk + 0.5) * (h / f64::from(n))
        })
        .collect();
    // A probe inside an active voxel has a triangle of that voxel within the voxel diagonal.
    let reach = (3.0 * h * h * 1.01) as f32;
    let tol = opts.planarity * h;
    let mut flags = Vec::with_capacity(active.len());
    for batch in active.keys.chunks(VOXELS_PER_BATCH) {
        let probes: Vec<Vec3> = batch
            .iter()
            .flat_map(|&k| {
                let corner = grid.vertex_pos(unpack(k));
                offsets.iter().map(move |&o| (corner + o).as_vec3())
            })
            .collect();
        let hits = bvh.closest_many(&probes, reach);
        let per_voxel = offsets.len();
        let batch_flags: Vec<VoxelFlags> = hits
            .par_chunks(per_voxel)
            .zip(probes.par_chunks(per_voxel))
            .map(|(hits, probes)| {
                let mut points = Vec::with_capacity(per_voxel);
                let mut face_normals = Vec::with_capacity(per_voxel);
                for (hit, &q) in hits.iter().zip(probes) {
                    // Never None for a probe of an active voxel; the unbounded query keeps the
                    // answer right even if rounding pushed the true distance past the cap.
                    if let Some(hit) = hit.or_else(|| bvh.closest(q, f32::INFINITY)) {
                        points.push(hit.point.as_dvec3());
                        face_normals.push(normals.face_normal(hit.triangle));
                    }
                }
                voxel_flags(&points, &face_normals, opts.normal_consistency, tol)
            })
            .collect();
        flags.extend(batch_flags);
    }
    Ok(flags)
}

/// [`ambiguity`] at each of `resolutions` for `mesh` (normalized frame), building the BVH and
/// normals once. Returns the stats in the order given.
pub fn ambiguity_stats(
    mesh: &TriMesh,
    resolutions: &[u32],
    opts: &DiagnosticOptions,
) -> Result<Vec<AmbiguityStats>> {
    opts.validate()?;
    mesh.validate()?;
    let grids = resolutions.iter().map(|&r| Grid::new(r)).collect::<Result<Vec<_>>>()?;
    let (bvh, normals) = rayon::join(|| MeshBvh::build(mesh), || Pseudonormals::new(mesh));
    grids
        .into_iter()
        .map(|grid| {
            let active = ActiveVoxels::find(mesh, grid);
            let flags = ambiguity(mesh, &active, &bvh, &normals, opts)?;
            Ok(AmbiguityStats::of(grid.res(), &flags))
        })
        .collect()
}

/// The flags of one voxel from its probes' closest points and triangle normals.
fn voxel_flags(points: &[DVec3], normals: &[Vec3], consistency: f32, tol: f64) -> VoxelFlags {
    let mut bits = 0;
    let unit: Vec<Vec3> = normals.iter().copied().filter(|n| *n != Vec3::ZERO).collect();
    let inconsistent = unit
        .iter()
        .enumerate()
        .any(|(a, na)| unit[a + 1..].iter().any(|nb| na.dot(*nb) < consistency));
    if inconsistent {
        bits |= VoxelFlags::TOPO_C;
    }
    if plane_deviation(points) > tol {
        bits |= VoxelFlags::HIGH_CURV;
    }
    VoxelFlags(bits)
}

/// The largest distance of `points` from their least-squares plane (0 for fewer than 4 points,
/// which always lie on a plane).
fn plane_deviation(points: &[DVec3]) -> f64 {
    if points.len() < 4 {
        return 0.0;
    }
    let centroid = points.iter().sum::<DVec3>() / points.len() as f64;
    let cov = points.iter().fold(DMat3::ZERO, |m, p| {
        let d = *p - centroid;
        m + DMat3::from_cols(d * d.x, d * d.y, d * d.z)
    });
    let normal = smallest_eigenvector(cov);
    points.iter().map(|p| (*p - centroid).dot(normal).abs()).fold(0.0, f64::max)
}

/// The unit eigenvector of the smallest eigenvalue of the symmetric matrix `m`, by cyclic Jacobi
/// rotations (Golub & Van Loan, *Matrix Computations*, §8.5): robust for repeated eigenvalues,
/// where closed forms lose the vector.
fn smallest_eigenvector(m: DMat3) -> DVec3 {
    let mut a = m.to_cols_array_2d();
    let mut v = DMat3::IDENTITY.to_cols_array_2d();
    for _ in 0..JACOBI_SWEEPS {
        let off = a[0][1] * a[0][1] + a[0][2] * a[0][2] + a[1][2] * a[1][2];
        let diag = a[0][0] * a[0][0] + a[1][1] * a[1][1] + a[2][2] * a[2][2];
        if off <= f64::EPSILON * f64::EPSILON * diag || off == 0.0 {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q] == 0.0 {
                continue;
            }
            // The rotation that zeroes a[p][q]: t = tan θ, the smaller root of t² + 2τt − 1 = 0.
            let tau = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = tau.signum() / (tau.abs() + (1.0 + tau * tau).sqrt());
            let c = 1.0 / (1.0 + t * t).sqrt();
            let s = t * c;
            // A ← A·J (columns p, q), then A ← Jᵀ·A (rows p, q).
            for row in &mut a {
                let (akp, akq) = (row[p], row[q]);
                row[p] = c * akp - s * akq;
                row[q] = s * akp + c * akq;
            }
            let (row_p, row_q) = (a[p], a[q]);
            a[p] = std::array::from_fn(|k| c * row_p[k] - s * row_q[k]);
            a[q] = std::array::from_fn(|k| s * row_p[k] + c * row_q[k]);
            for row in &mut v {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let smallest = (0..3).min_by(|&i, &j| a[i][i].total_cmp(&a[j][j])).unwrap_or(0);
    // `a[i][j]` and `v[i][j]` are read as row i, column j (a is symmetric, v starts at the
    // identity, so the storage order does not matter); the eigenvectors are v's columns.
    DVec3::new(v[0][smallest], v[1][smallest], v[2][smallest]).normalize_or_zero()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::closest::test_meshes::icosphere;

    /// A unit-weight eigen test is exact to a few ulps of the matrix norm.
    const EIGEN_TOL: f64 = 1e-9;

    #[test]
    fn jacobi_finds_the_smallest_eigenvector() {
        let r = DMat3::from_euler(glam::EulerRot::XYZ, 0.3, -1.1, 0.7);
        for diag in
            [DVec3::new(3.0, 1.0, 0.01), DVec3::new(2.0, 2.0, 0.5), DVec3::new(1.0, 1.0, 1.0)]
        {
            let m = r * DMat3::from_diagonal(diag) * r.transpose();
            let v = smallest_eigenvector(m);
            let lambda = diag.min_element();
            assert!((m * v - lambda * v).length() < EIGEN_TOL, "{diag:?}: {v:?}");
            assert!((v.length() - 1.0).abs() < EIGEN_TOL);
        }
    }

    #[test]
    fn plane_deviation_is_zero_on_a_plane_and_the_offset_off_it() {
        let n = DVec3::new(1.0, 2.0, -0.5).normalize();
        let (u, w) = n.any_orthonormal_pair();
        let mut pts: Vec<DVec3> =
            (0..9).map(|i| u * f64::from(i % 3) + w * f64::from(i / 3) * 0.7).collect();
        assert!(plane_deviation(&pts) < EIGEN_TOL);
        // The middle point lifted by d: by symmetry the best plane only shifts, by d/9, so the
        // middle point is 8d/9 from it.
        let d = 0.01;
        pts[4] += n * d;
        assert!(
            (plane_deviation(&pts) - 8.0 * d / 9.0).abs() < EIGEN_TOL,
            "{}",
            plane_deviation(&pts)
        );
        assert_eq!(plane_deviation(&pts[..3]), 0.0);
    }

    #[test]
    fn options_are_checked() {
        assert!(DiagnosticOptions::default().validate().is_ok());
        for bad in [
            DiagnosticOptions { probes_per_axis: 0, ..Default::default() },
            DiagnosticOptions { probes_per_axis: 9, ..Default::default() },
            DiagnosticOptions { normal_consistency: 1.5, ..Default::default() },
            DiagnosticOptions { planarity: 0.0, ..Default::default() },
            DiagnosticOptions { planarity: f64::NAN, ..Default::default() },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn a_sphere_is_ambiguous_on_a_coarse_grid_only() {
        // Radius R = 0.1. The probes of a voxel span about (2/3)·h·√3 of the surface: at r = 16
        // (h = 0.625 R) an arc of ~41°, beyond the 25° normal tolerance and sagging by more
        // than 5 % of h; at r = 128 an arc of ~5°, well within both tolerances.
        let sphere = icosphere(5, 0.1);
        let stats =
            ambiguity_stats(&sphere, &[16, 128], &DiagnosticOptions::default()).expect("stats");
        let (coarse, fine) = (stats[0], stats[1]);
        assert!(coarse.topo_c > 0 && coarse.high_curv > 0, "{coarse:?}");
        assert_eq!(fine.any, 0, "{fine:?}");
        for s in &stats {
            assert!(s.active_voxels > 0);
            assert!(s.any >= s.topo_c.max(s.high_curv) && s.any <= s.topo_c + s.high_curv);
            for share in [s.topo_c_share, s.high_curv_share, s.any_share] {
                assert!((0.0..=1.0).contains(&share), "{s:?}");
            }
        }
    }

    #[test]
    fn flags_do_not_depend_on_the_thread_count() {
        let sphere = icosphere(4, 0.1);
        let active = ActiveVoxels::find(&sphere, Grid::new(16).expect("grid"));
        let (bvh, normals) = (MeshBvh::build(&sphere), Pseudonormals::new(&sphere));
        let run = || ambiguity(&sphere, &active, &bvh, &normals, &DiagnosticOptions::default());
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
        let serial = one.install(run).expect("flags");
        assert_eq!(serial, run().expect("flags"));
        assert_eq!(serial.len(), active.len());
        assert!(serial.iter().any(|f| f.any()), "r = 16 on R = 0.1 has ambiguous voxels");
    }
}
