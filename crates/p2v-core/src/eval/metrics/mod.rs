//! Quality metrics between a reference mesh and a candidate (SPEC §6).
//!
//! Everything is computed in the normalized frame: callers map both meshes with the reference's
//! [`crate::Normalization`] first. Values are raw, in normalized units (squared units for
//! `CD-L2`); reports show Chamfer distances and EMD ×10³ and say so.
//!
//! - [`sample_surface`]: area-uniform, seeded samples (100,000 per mesh by default).
//! - [`NnDistances`]: exact nearest-neighbour distances both ways, from which [`Chamfer`] and
//!   every [`FScore`] come without querying twice.
//! - [`emd()`]: mean matched distance of an ε-optimal assignment (auction algorithm) between
//!   2,048-point subsets.
//! - [`P2s`]: exact point-to-surface distances, which, unlike the point-sampled metrics, have no
//!   sampling floor. The distances come from a closest-point query on the other mesh.
//! - [`sampling_floor`]: a mesh against an independent resample of itself, the best score that
//!   the point-sampled metrics can give at this sample count.
//!
//! Topology counts come from [`TriMesh::topology`].

mod emd;
mod nn;

pub use crate::geom::sample::{SurfaceSamples, sample_surface, sample_surface_with_triangles};
pub use emd::{EMD_EPSILON, emd, emd_with_epsilon, subsample};
pub use nn::{Chamfer, FScore, NnDistances, chamfer, nn_dist_sq};

use glam::Vec3;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::geom::closest::MeshBvh;
use crate::geom::mesh::{Topology, TriMesh};

/// Flipped into [`MetricOptions::seed`] for the second sample of [`sampling_floor`], so that
/// the mesh is sampled independently twice.
const FLOOR_STREAM: u64 = 0xCA1D_0000_0000_0001;

/// Flipped into [`MetricOptions::seed`] to pick the EMD subsets, the same indices on both
/// sides: identical sample sets then give identical subsets and an EMD of 0.
const SUBSAMPLE_STREAM: u64 = 0xE3D0_0000_0000_0002;

/// Point-to-surface distances from samples of one mesh to the other mesh's triangles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct P2s {
    /// Mean Euclidean distance, in the samples' units.
    pub mean: f64,
    /// Largest distance (a one-sided Hausdorff distance, up to sampling).
    pub max: f64,
}

impl P2s {
    /// Mean and max of exact point-to-surface `distances` (Euclidean, not squared), e.g. from a
    /// closest-point query of each sample against the other mesh.
    ///
    /// Deterministic summation in f64. Cost `O(n)`. Fails when `distances` is empty or holds a
    /// negative or non-finite value (a query that found no triangle).
    pub fn from_distances(distances: &[f32]) -> Result<Self> {
        if distances.is_empty() {
            return Err(Error::options("point-to-surface metrics of no samples"));
        }
        if let Some(d) = distances.iter().find(|d| !(d.is_finite() && **d >= 0.0)) {
            return Err(Error::options(format!("point-to-surface distance {d} is not valid")));
        }
        Ok(P2s {
            mean: nn::ordered_sum(distances, |d| d) / distances.len() as f64,
            max: f64::from(distances.iter().copied().fold(0.0, f32::max)),
        })
    }
}

/// What to compute and with how many points.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MetricOptions {
    /// Surface samples per mesh (SPEC §6: 100,000).
    pub samples: usize,
    /// Points per side of the EMD, picked from the samples (SPEC §6: 2,048).
    pub emd_points: usize,
    /// Seed of the sampling and of the EMD subsets.
    pub seed: u64,
    /// F-score thresholds, in normalized units.
    pub taus: Vec<f64>,
}

impl Default for MetricOptions {
    fn default() -> Self {
        MetricOptions {
            samples: 100_000,
            emd_points: 2048,
            seed: 0x5EED,
            taus: vec![0.002, 0.005, 0.01],
        }
    }
}

/// Most surface samples per mesh [`MetricOptions::validate`] accepts, 100 times SPEC §6's: a
/// larger count is refused up front rather than ending in a failed allocation (`p2v eval` of
/// two meshes with 1,000,000 samples each peaked at 166 MB, so about 1.7 GB at this limit).
pub const MAX_SAMPLES: usize = 10_000_000;

/// Most EMD points per side [`MetricOptions::validate`] accepts, 8 times SPEC §6's: the
/// auction's time grows at least with the square of the count (`p2v eval` of spot against
/// suzanne, two threads: 4.4 s with 2,048 points, 7.3 s with 8,192), so 200,000 would take half
/// an hour or more by the square alone (a run of it was stopped after 60 s).
pub const MAX_EMD_POINTS: usize = 16_384;

impl MetricOptions {
    /// Checks that the counts are positive, `emd_points <= samples`, neither above its limit
    /// ([`MAX_SAMPLES`], [`MAX_EMD_POINTS`]), and every τ is positive and finite.
    pub fn validate(&self) -> Result<()> {
        if self.samples == 0 || self.emd_points == 0 || self.emd_points > self.samples {
            return Err(Error::options(format!(
                "need 0 < emd_points ({}) <= samples ({})",
                self.emd_points, self.samples
            )));
        }
        if self.samples > MAX_SAMPLES {
            return Err(Error::options(format!(
                "samples ({}) must be at most {MAX_SAMPLES}",
                self.samples
            )));
        }
        if self.emd_points > MAX_EMD_POINTS {
            return Err(Error::options(format!(
                "emd_points ({}) must be at most {MAX_EMD_POINTS}: the EMD's time grows with its square",
                self.emd_points
            )));
        }
        if let Some(t) = self.taus.iter().find(|t| !(t.is_finite() && **t > 0.0)) {
            return Err(Error::options(format!("F-score threshold {t} is not positive")));
        }
        Ok(())
    }
}

/// Every metric of a candidate against a reference, in the normalized frame, raw units.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    /// Points sampled on (or given for) the reference.
    pub reference_samples: usize,
    /// Points sampled on (or given for) the candidate.
    pub candidate_samples: usize,
    /// The seed the samples and EMD subsets came from.
    pub seed: u64,
    /// Chamfer distances (reports: ×10³).
    pub chamfer: Chamfer,
    /// F-scores, one per threshold of [`MetricOptions::taus`], in that order.
    pub fscores: Vec<FScore>,
    /// Earth mover's distance between `emd_points`-point subsets (reports: ×10³).
    pub emd: f64,
    /// Points per side of the EMD.
    pub emd_points: usize,
    /// How far `emd` may lie above the exact EMD of the same subsets ([`EMD_EPSILON`]).
    pub emd_bound: f64,
    /// Reference samples to the candidate's triangles; `None` where not computed.
    pub p2s_ref_to_cand: Option<P2s>,
    /// Candidate samples to the reference's triangles; `None` where not computed.
    pub p2s_cand_to_ref: Option<P2s>,
    /// The candidate's topology; `None` for bare point sets.
    pub topology: Option<Topology>,
}

/// The point-set metrics (Chamfer, F-scores, EMD) of `candidate` against `reference`.
///
/// Uses `opts.emd_points`, `opts.seed` (for the EMD subsets) and `opts.taus`; the sets are
/// used as given, whatever their size. The p2s and topology fields are `None`. Cost: two
/// kd-trees and `n + m` parallel queries (about 50 ms for 100k points per side of a curved
/// surface on two cores, up to 4× more when many points share a coordinate, as on
/// axis-aligned faces), next to one auction on `emd_points` per side (about 0.1 s at 2,048,
/// one thread). Fails for invalid options or sets smaller than `opts.emd_points`.
pub fn compare_point_sets(
    reference: &[Vec3],
    candidate: &[Vec3],
    opts: &MetricOptions,
) -> Result<Comparison> {
    opts.validate()?;
    let subsets = || -> Result<f64> {
        let seed = opts.seed ^ SUBSAMPLE_STREAM;
        let (r, c) = (
            subsample(reference, opts.emd_points, seed)?,
            subsample(candidate, opts.emd_points, seed)?,
        );
        emd(&r, &c)
    };
    let (nn, emd) = rayon::join(|| NnDistances::compute(reference, candidate), subsets);
    let nn = nn?;
    Ok(Comparison {
        reference_samples: reference.len(),
        candidate_samples: candidate.len(),
        seed: opts.seed,
        chamfer: nn.chamfer(),
        fscores: opts.taus.iter().map(|&tau| nn.fscore(tau)).collect(),
        emd: emd?,
        emd_points: opts.emd_points,
        emd_bound: EMD_EPSILON,
        p2s_ref_to_cand: None,
        p2s_cand_to_ref: None,
        topology: None,
    })
}

/// Samples `opts.samples` points on each mesh and computes [`compare_point_sets`], the exact
/// point-to-surface distances both ways and the candidate's topology.
///
/// Both meshes are sampled from the same seed (common random numbers), so a mesh compared with
/// itself scores exactly 0 (CD, EMD) and 1 (F-scores): a metric of a mesh and itself must
/// vanish. Two different triangulations (a decoded mesh and its input) pick different
/// triangles from the same random numbers, so their samples are as independent as two seeds
/// would make them and the point-sampled metrics carry the [`sampling_floor`].
///
/// Both meshes must already be in the normalized frame. Cost: the sampling plus
/// [`compare_point_sets`] plus a BVH and exact point-to-surface query per side
/// ([`p2s_to_mesh`]) plus [`TriMesh::topology`].
pub fn compare_meshes(
    reference: &TriMesh,
    candidate: &TriMesh,
    opts: &MetricOptions,
) -> Result<Comparison> {
    compare_sampled(reference, candidate, opts, opts.seed)
}

/// [`compare_meshes`] with the candidate sampled from `candidate_seed`.
fn compare_sampled(
    reference: &TriMesh,
    candidate: &TriMesh,
    opts: &MetricOptions,
    candidate_seed: u64,
) -> Result<Comparison> {
    opts.validate()?;
    let (r, c) = rayon::join(
        || sample_surface(reference, opts.samples, opts.seed),
        || sample_surface(candidate, opts.samples, candidate_seed),
    );
    let (r, c) = (r?, c?);
    let mut comparison = compare_point_sets(&r, &c, opts)?;
    let (to_cand, to_ref) = rayon::join(
        || p2s_to_mesh(&r, &MeshBvh::build(candidate)),
        || p2s_to_mesh(&c, &MeshBvh::build(reference)),
    );
    comparison.p2s_ref_to_cand = Some(to_cand?);
    comparison.p2s_cand_to_ref = Some(to_ref?);
    comparison.topology = Some(candidate.topology());
    Ok(comparison)
}

/// Reach of the first pass of [`p2s_to_mesh`], normalized units: a quarter voxel at 256, farther
/// than most samples of a decoded mesh lie from its input (mean p2s 2–12×10⁻⁵ at 128–256).
const P2S_FIRST_REACH: f32 = 1.0 / 1024.0;

/// Each further pass of [`p2s_to_mesh`] reaches this many times farther.
const P2S_REACH_GROWTH: f32 = 4.0;

/// Past this reach (normalized units: beyond the unit cube's diagonal) the last pass is
/// unbounded.
const P2S_LAST_REACH: f32 = 4.0;

/// Exact distances from `samples` to the nearest point of the triangles behind `bvh`
/// (normalized units). Cost `O(n log T)`, parallel.
///
/// The queries go in passes of growing reach (`P2S_FIRST_REACH`, ×`P2S_REACH_GROWTH`, …,
/// then unbounded), each pass asking only the samples the previous one found nothing for. A
/// capped query returns exactly what an unbounded one would whenever the nearest point lies
/// within the cap, so the distances are the same; but where the query lies in the plane of
/// many triangles (a CAD face on a grid plane, decoded by grid-SDF), an unbounded search meets
/// many boxes at distance 0 and visits far leaves first. Measured on ADIS16480.STL against its
/// grid-SDF decode at 256, 100,000 samples: 34.6 s unbounded, 0.59 s in passes.
pub fn p2s_to_mesh(samples: &[Vec3], bvh: &MeshBvh) -> Result<P2s> {
    let mut d = vec![f32::INFINITY; samples.len()];
    let mut pending: Vec<usize> = (0..samples.len()).collect();
    let mut reach = P2S_FIRST_REACH;
    while !pending.is_empty() {
        let cap = if reach > P2S_LAST_REACH { f32::INFINITY } else { reach * reach };
        let queries: Vec<Vec3> = pending.iter().map(|&i| samples[i]).collect();
        let hits = bvh.closest_many(&queries, cap);
        let mut missed = Vec::new();
        for (&i, hit) in pending.iter().zip(&hits) {
            match hit {
                Some(h) => d[i] = h.dist_sq.sqrt(),
                None => missed.push(i),
            }
        }
        if cap == f32::INFINITY {
            // An unbounded query finds nothing only on an empty mesh: the infinite distances
            // left make `from_distances` fail.
            break;
        }
        pending = missed;
        reach *= P2S_REACH_GROWTH;
    }
    P2s::from_distances(&d)
}

/// The metrics of `mesh` against an independent resample of itself: the floor below which no
/// candidate can score on the point-sampled metrics at `opts.samples` points (SPEC §6: at 100k
/// points CD-L1 ≈ 2×10⁻³ and F@0.002 ≈ 0.5 on a normalized mesh, whatever the decoder).
///
/// [`compare_meshes`]`(mesh, mesh, opts)` with the second sample drawn from an independent
/// stream of `opts.seed`; same cost.
pub fn sampling_floor(mesh: &TriMesh, opts: &MetricOptions) -> Result<Comparison> {
    compare_sampled(mesh, mesh, opts, opts.seed ^ FLOOR_STREAM)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Relative tolerance of the floor against its closed form: the statistical error of a
    /// mean over 20,000 samples is about 0.4 % (1σ), and the cube's edges, where neighbours
    /// are found across the fold, shorten distances by about 1 %.
    const FLOOR_REL_TOL: f64 = 0.03;

    /// Absolute tolerance of F-score shares against their closed form: a few binomial σ
    /// (σ ≈ 0.003 at 20,000 samples).
    const SHARE_TOL: f64 = 0.015;

    /// An axis-aligned cube with side 0.8 in the normalized frame, 12 outward triangles.
    fn cube() -> TriMesh {
        let positions = (0..8)
            .map(|i| {
                (Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, (i >> 2) as f32) - 0.5) * 0.8
            })
            .collect();
        let quads =
            [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let triangles =
            quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        TriMesh::new(positions, triangles).expect("valid cube")
    }

    fn small_options() -> MetricOptions {
        MetricOptions { samples: 20_000, emd_points: 128, ..MetricOptions::default() }
    }

    #[test]
    fn floor_matches_poisson_nearest_neighbour_statistics() {
        // Two independent uniform samples of density λ = N / area on a surface: the distance
        // from a point to the nearest of the other set has P(d > r) = exp(-λπr²), so
        // E[d] = 1 / (2√λ), E[d²] = 1 / (πλ), and the share within τ is 1 - exp(-λπτ²).
        let (mesh, opts) = (cube(), small_options());
        let floor = sampling_floor(&mesh, &opts).expect("floor");
        let lambda = opts.samples as f64 / mesh.area();
        let pi = std::f64::consts::PI;
        let (l1, l2) = (0.5 / lambda.sqrt(), 1.0 / (pi * lambda));
        assert!((floor.chamfer.l1 / l1 - 1.0).abs() < FLOOR_REL_TOL, "{:?} vs {l1}", floor.chamfer);
        assert!((floor.chamfer.l2 / l2 - 1.0).abs() < FLOOR_REL_TOL, "{:?} vs {l2}", floor.chamfer);
        for fs in &floor.fscores {
            let share = 1.0 - (-lambda * pi * fs.tau * fs.tau).exp();
            for got in [fs.precision, fs.recall, fs.f] {
                assert!((got - share).abs() < SHARE_TOL, "{fs:?} vs {share}");
            }
        }
        assert!(floor.emd > floor.chamfer.l1, "one-to-one matching cannot beat nearest neighbours");
        assert_eq!(floor.topology, Some(mesh.topology()));
        let same = compare_meshes(&mesh, &mesh, &opts).expect("compare");
        assert_eq!((same.chamfer, same.emd), (Chamfer { l1: 0.0, l2: 0.0 }, 0.0));
        assert!(same.fscores.iter().all(|f| f.f == 1.0), "{:?}", same.fscores);
    }

    #[test]
    fn identical_point_sets_score_perfectly() {
        let opts = small_options();
        let s = sample_surface(&cube(), 5_000, 1).expect("samples");
        let c = compare_point_sets(&s, &s, &opts).expect("compare");
        assert_eq!(c.chamfer, Chamfer { l1: 0.0, l2: 0.0 });
        assert!(c.fscores.iter().all(|f| f.f == 1.0));
        assert!(c.emd <= c.emd_bound, "{}", c.emd);
        assert_eq!((c.reference_samples, c.emd_points, c.topology), (5_000, 128, None));
        assert_eq!(c.fscores.iter().map(|f| f.tau).collect::<Vec<_>>(), opts.taus);
        let json = serde_json::to_string(&c).expect("serializable");
        assert!(json.contains("\"fscores\"") && json.contains("\"p2s_ref_to_cand\""));
    }

    /// Prints the cost of the metrics at SPEC §6 sizes; no assertion, since timings depend on
    /// the machine. Run: `cargo test --release -p p2v-core --lib metrics::tests::timings --
    /// --ignored --nocapture`.
    #[test]
    #[ignore = "timing printout, run in release"]
    fn timings() {
        use std::time::Instant;
        let opts = MetricOptions::default();
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../p2v-cli/assets/spot.obj");
        let (models, _) = tobj::load_obj(path, &tobj::GPU_LOAD_OPTIONS).expect("spot.obj");
        let m = &models[0].mesh;
        let mesh = TriMesh::new(
            m.positions.chunks_exact(3).map(Vec3::from_slice).collect(),
            m.indices.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(),
        )
        .expect("valid mesh");
        let reference = crate::Normalization::fit(&mesh, crate::geom::normalize::DEFAULT_MARGIN)
            .expect("normalization")
            .apply(&mesh);
        // A candidate 2×10⁻³ off the reference almost everywhere, like a decoded mesh.
        let candidate = reference.map_positions(|p| p * 1.005);
        let t = Instant::now();
        let r = sample_surface(&reference, opts.samples, opts.seed).expect("samples");
        let c = sample_surface(&candidate, opts.samples, opts.seed).expect("samples");
        let sampling = t.elapsed();
        let t = Instant::now();
        let nn = NnDistances::compute(&r, &c).expect("distances");
        let (ch, fs): (Chamfer, Vec<FScore>) =
            (nn.chamfer(), opts.taus.iter().map(|&tau| nn.fscore(tau)).collect());
        let nn_time = t.elapsed();
        let seed = opts.seed ^ SUBSAMPLE_STREAM;
        let (rs, cs) = (
            subsample(&r, opts.emd_points, seed).expect("subset"),
            subsample(&c, opts.emd_points, seed).expect("subset"),
        );
        let t = Instant::now();
        let e = emd(&rs, &cs).expect("emd");
        let emd_time = t.elapsed();
        let t = Instant::now();
        let all = compare_meshes(&reference, &candidate, &opts).expect("compare");
        let total = t.elapsed();
        println!(
            "{} threads: sampling 2×{}: {sampling:?}; chamfer+F-scores: {nn_time:?}; \
             EMD {}: {emd_time:?}; compare_meshes: {total:?}",
            rayon::current_num_threads(),
            opts.samples,
            opts.emd_points
        );
        println!("CD-L1 {:.4e} CD-L2 {:.4e} EMD {e:.4e} {fs:?}", ch.l1, ch.l2);
        println!("{}", serde_json::to_string(&all).expect("json"));
    }

    #[test]
    fn p2s_passes_equal_a_brute_force_scan_at_every_distance() {
        // Samples from on the surface to far outside the cube, so that every pass of growing
        // reach (and the unbounded last one) answers some of them.
        let mesh = cube();
        let on = sample_surface(&mesh, 200, 3).expect("samples");
        let samples: Vec<Vec3> = on
            .iter()
            .enumerate()
            .map(|(i, p)| *p * (1.0 + [0.0, 1e-4, 2e-3, 3e-2, 0.4, 5.0, 30.0][i % 7]))
            .collect();
        let brute: Vec<f32> = samples
            .iter()
            .map(|&q| {
                (0..mesh.triangles.len())
                    .map(|t| {
                        let (p, _) = crate::geom::closest::closest_on_triangle(q, mesh.corners(t));
                        (q - p).length()
                    })
                    .fold(f32::INFINITY, f32::min)
            })
            .collect();
        let got = p2s_to_mesh(&samples, &MeshBvh::build(&mesh)).expect("p2s");
        assert_eq!(got, P2s::from_distances(&brute).expect("brute"));
        assert!(got.max > 4.0, "far samples took part: {got:?}");
    }

    #[test]
    fn p2s_takes_mean_and_max() {
        let p = P2s::from_distances(&[0.0, 0.25, 0.5]).expect("valid");
        assert_eq!(p, P2s { mean: 0.25, max: 0.5 });
        assert!(P2s::from_distances(&[]).is_err());
        assert!(P2s::from_distances(&[0.1, f32::INFINITY]).is_err());
        assert!(P2s::from_distances(&[f32::NAN]).is_err());
    }

    #[test]
    fn bad_options_fail() {
        let s = sample_surface(&cube(), 100, 1).expect("samples");
        let bad = [
            MetricOptions { samples: 0, ..small_options() },
            MetricOptions { emd_points: 0, ..small_options() },
            MetricOptions { taus: vec![0.01, -1.0], ..small_options() },
            MetricOptions { taus: vec![f64::NAN], ..small_options() },
            MetricOptions { samples: MAX_SAMPLES + 1, ..small_options() },
            MetricOptions { emd_points: MAX_EMD_POINTS + 1, samples: 1 << 20, ..small_options() },
        ];
        for opts in &bad {
            assert!(opts.validate().is_err(), "{opts:?}");
            assert!(compare_point_sets(&s, &s, opts).is_err(), "{opts:?}");
        }
        assert!(MetricOptions::default().validate().is_ok());
        let at_limits =
            MetricOptions { samples: MAX_SAMPLES, emd_points: MAX_EMD_POINTS, ..small_options() };
        assert!(at_limits.validate().is_ok());
        // Fewer points than the EMD needs.
        assert!(compare_point_sets(&s, &s, &small_options()).is_err());
    }
}
