//! A [`Comparison`] in the units reports use (SPEC §6), and the comparison of two meshes in the
//! reference's normalized frame that `p2v eval` prints.

use p2v_core::eval::metrics::{Comparison, MetricOptions, compare_meshes, sampling_floor};
use p2v_core::geom::normalize::DEFAULT_MARGIN;
use p2v_core::{Normalization, Result, Topology, TriMesh};
use serde::Serialize;

/// Reports show distances in thousandths of the normalized cube (SPEC §6).
pub const REPORT_SCALE: f64 = 1e3;

/// F-score at one threshold.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FAt {
    /// The threshold τ, normalized units (not scaled).
    pub tau: f64,
    /// F-score in `[0, 1]`. Best: 1.
    pub f: f64,
    /// Share of candidate samples within τ of the reference samples. Best: 1.
    pub precision: f64,
    /// Share of reference samples within τ of the candidate samples. Best: 1.
    pub recall: f64,
}

/// Every metric of a candidate against a reference, distances ×10³ of the normalized cube (the
/// `_e3` fields; CD-L2 in squared units ×10³). Best value of every distance: 0.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scores {
    /// Chamfer L1 ×10³: ½ (mean NN distance ref→cand + cand→ref) of the surface samples.
    pub cd_l1_e3: f64,
    /// Chamfer L2 ×10³: the same with squared distances.
    pub cd_l2_e3: f64,
    /// Earth mover's distance ×10³ between the EMD subsets.
    pub emd_e3: f64,
    /// F-scores, in the order of [`MetricOptions::taus`].
    pub fscores: Vec<FAt>,
    /// Point-to-surface mean ×10³, the average of both directions. Has no sampling floor.
    pub p2s_mean_e3: f64,
    /// Point-to-surface max ×10³, the larger direction (a Hausdorff distance up to sampling).
    pub p2s_max_e3: f64,
    /// Mean ×10³ from the reference's samples to the candidate's triangles.
    pub p2s_ref_to_cand_e3: f64,
    /// Mean ×10³ from the candidate's samples to the reference's triangles.
    pub p2s_cand_to_ref_e3: f64,
    /// Samples per mesh.
    pub samples: usize,
    /// Points per side of the EMD.
    pub emd_points: usize,
}

impl Scores {
    /// The scores of `c`; p2s fields are 0 where `c` has no p2s (bare point sets).
    pub fn from_comparison(c: &Comparison) -> Scores {
        let (to_cand, to_ref) = (c.p2s_ref_to_cand, c.p2s_cand_to_ref);
        let mean = |p: Option<p2v_core::eval::metrics::P2s>| p.map_or(0.0, |p| p.mean);
        let max = |p: Option<p2v_core::eval::metrics::P2s>| p.map_or(0.0, |p| p.max);
        Scores {
            cd_l1_e3: c.chamfer.l1 * REPORT_SCALE,
            cd_l2_e3: c.chamfer.l2 * REPORT_SCALE,
            emd_e3: c.emd * REPORT_SCALE,
            fscores: c
                .fscores
                .iter()
                .map(|f| FAt { tau: f.tau, f: f.f, precision: f.precision, recall: f.recall })
                .collect(),
            p2s_mean_e3: 0.5 * (mean(to_cand) + mean(to_ref)) * REPORT_SCALE,
            p2s_max_e3: max(to_cand).max(max(to_ref)) * REPORT_SCALE,
            p2s_ref_to_cand_e3: mean(to_cand) * REPORT_SCALE,
            p2s_cand_to_ref_e3: mean(to_ref) * REPORT_SCALE,
            samples: c.reference_samples,
            emd_points: c.emd_points,
        }
    }

    /// The F-score at the first threshold (the paper's τ = 0.002), or 0 when none was asked.
    pub fn f_first(&self) -> f64 {
        self.fscores.first().map_or(0.0, |f| f.f)
    }
}

/// Two meshes compared in the reference's normalized frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MeshEvaluation {
    /// The normalization fitted on the reference (default margin) and applied to both.
    pub normalization: Normalization,
    /// The candidate against the reference.
    pub scores: Scores,
    /// The reference against an independent resample of itself: the best the point-sampled
    /// metrics can score (its p2s is 0 up to rounding).
    pub floor: Scores,
    /// The reference's topology.
    pub reference_topology: Topology,
    /// The candidate's topology.
    pub candidate_topology: Topology,
}

/// Compares `candidate` with `reference` (both in the same input frame) in the reference's
/// normalized frame: the normalization is fitted on `reference` alone and applied to both, so
/// a candidate that is off in scale or position scores as such.
///
/// Cost: two [`compare_meshes`] (the pair and the floor), run side by side.
pub fn evaluate_meshes(
    reference: &TriMesh,
    candidate: &TriMesh,
    opts: &MetricOptions,
) -> Result<MeshEvaluation> {
    let normalization = Normalization::fit(reference, DEFAULT_MARGIN)?;
    let (r, c) = (normalization.apply(reference), normalization.apply(candidate));
    let (pair, floor) = rayon::join(|| compare_meshes(&r, &c, opts), || sampling_floor(&r, opts));
    let (pair, floor) = (pair?, floor?);
    Ok(MeshEvaluation {
        normalization,
        scores: Scores::from_comparison(&pair),
        floor: Scores::from_comparison(&floor),
        reference_topology: reference.topology(),
        candidate_topology: pair.topology.unwrap_or_else(|| candidate.topology()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use p2v_core::glam::Vec3;

    /// A closed mesh that is quick to sample: an axis-aligned cube of side `size`.
    fn cube(size: f32) -> TriMesh {
        let positions = (0..8)
            .map(|i| {
                (Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, (i >> 2) as f32) - 0.5) * size
            })
            .collect();
        let quads =
            [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let triangles =
            quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        TriMesh::new(positions, triangles).expect("cube")
    }

    fn small() -> MetricOptions {
        MetricOptions { samples: 20_000, emd_points: 256, ..MetricOptions::default() }
    }

    /// p2s of samples taken on the surface itself: rounding of f32 closest points, ×10³.
    const ON_SURFACE_E3: f64 = 1e-3;

    #[test]
    fn identical_meshes_score_perfectly_and_the_floor_does_not() {
        let m = cube(3.0);
        let e = evaluate_meshes(&m, &m, &small()).expect("eval");
        let s = &e.scores;
        assert_eq!((s.cd_l1_e3, s.cd_l2_e3, s.emd_e3), (0.0, 0.0, 0.0));
        assert!(s.fscores.iter().all(|f| f.f == 1.0), "{s:?}");
        assert!(s.p2s_mean_e3 < ON_SURFACE_E3 && s.p2s_max_e3 < ON_SURFACE_E3, "{s:?}");
        assert_eq!(s.fscores.len(), 3);
        // Two independent samples of the same surface are never identical.
        assert!(e.floor.cd_l1_e3 > 0.0 && e.floor.f_first() < 1.0, "{:?}", e.floor);
        assert!(e.floor.p2s_mean_e3 < ON_SURFACE_E3);
        assert_eq!(e.reference_topology, e.candidate_topology);
    }

    #[test]
    fn a_scaled_copy_is_off_by_the_known_distance_in_the_reference_frame() {
        // Normalized, the reference cube has side 1 - 2/64; the candidate is 2 % larger in the
        // input frame, so each face lies 1 % of the side outside the reference's.
        let (r, c) = (cube(3.0), cube(3.06));
        let e = evaluate_meshes(&r, &c, &small()).expect("eval");
        let side = 1.0 - 2.0 * DEFAULT_MARGIN;
        let offset_e3 = 0.01 * side * REPORT_SCALE;
        // Reference samples near the cube's edges reach the candidate's faces at the offset
        // too, and candidate samples beyond the reference's edges are farther: 10 % covers both.
        let tol = 0.1 * offset_e3;
        assert!((e.scores.p2s_ref_to_cand_e3 - offset_e3).abs() < tol, "{:?}", e.scores);
        assert!(e.scores.p2s_cand_to_ref_e3 >= offset_e3 - tol, "{:?}", e.scores);
        assert!(e.scores.cd_l1_e3 > e.floor.cd_l1_e3);
    }
}
