//! Per-preset means over the meshes (the paper's tables are dataset means), pooled artifact
//! shares per resolution, and the p2s ratios of the token presets to the grid-SDF baseline.

use p2v_core::eval::diagnostics::AmbiguityStats;
use serde::Serialize;

use crate::preset::{EvalPreset, PresetKind};
use crate::run::{MeshInfo, PresetRun};

/// One preset, averaged over the meshes it ran on. Distances ×10³ as in [`crate::Scores`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PresetSummary {
    /// The preset's name.
    pub preset: String,
    /// Its family.
    pub kind: PresetKind,
    /// Decode grid resolution.
    pub res: u32,
    /// Numbers per primitive.
    pub dim: u32,
    /// Meshes it ran on.
    pub meshes: usize,
    /// Mean primitives per mesh.
    pub tokens: f64,
    /// Mean CD-L1 ×10³.
    pub cd_l1_e3: f64,
    /// Mean CD-L2 ×10³.
    pub cd_l2_e3: f64,
    /// Mean EMD ×10³.
    pub emd_e3: f64,
    /// Mean F-score per threshold, in [`p2v_core::eval::metrics::MetricOptions::taus`] order.
    pub fscores: Vec<f64>,
    /// Mean of the per-mesh mean p2s ×10³.
    pub p2s_mean_e3: f64,
    /// Mean of the per-mesh max p2s ×10³.
    pub p2s_max_e3: f64,
    /// Mean floor CD-L1 ×10³ of the same meshes.
    pub floor_cd_l1_e3: f64,
    /// Mean floor F-score at the first threshold of the same meshes.
    pub floor_f: f64,
    /// Mean floor EMD ×10³ of the same meshes.
    pub floor_emd_e3: f64,
    /// Boundary edges, summed over the meshes. Best: 0.
    pub boundary_edges: usize,
    /// Non-manifold edges, summed over the meshes. Best: 0.
    pub non_manifold_edges: usize,
    /// Decoded meshes with no boundary and no non-manifold edge.
    pub watertight: usize,
    /// Mean encode seconds.
    pub encode_seconds: f64,
    /// Mean decode seconds.
    pub decode_seconds: f64,
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { 0.0 } else { sum / n as f64 }
}

impl PresetSummary {
    /// One summary per preset (in `presets` order) that ran on at least one mesh.
    pub fn of_all(
        presets: &[EvalPreset],
        meshes: &[MeshInfo],
        runs: &[PresetRun],
    ) -> Vec<PresetSummary> {
        presets
            .iter()
            .filter_map(|p| {
                let name = p.name();
                let rows: Vec<&PresetRun> = runs.iter().filter(|r| r.preset == name).collect();
                if rows.is_empty() {
                    return None;
                }
                let floors: Vec<&MeshInfo> =
                    meshes.iter().filter(|m| rows.iter().any(|r| r.mesh == m.file)).collect();
                let taus = rows[0].scores.fscores.len();
                let m = |f: fn(&PresetRun) -> f64| mean(rows.iter().map(|r| f(r)));
                Some(PresetSummary {
                    preset: name,
                    kind: p.kind(),
                    res: p.decode_res(),
                    dim: p.dim(),
                    meshes: rows.len(),
                    tokens: m(|r| r.tokens as f64),
                    cd_l1_e3: m(|r| r.scores.cd_l1_e3),
                    cd_l2_e3: m(|r| r.scores.cd_l2_e3),
                    emd_e3: m(|r| r.scores.emd_e3),
                    fscores: (0..taus)
                        .map(|i| mean(rows.iter().map(|r| r.scores.fscores[i].f)))
                        .collect(),
                    p2s_mean_e3: m(|r| r.scores.p2s_mean_e3),
                    p2s_max_e3: m(|r| r.scores.p2s_max_e3),
                    floor_cd_l1_e3: mean(floors.iter().map(|f| f.floor.cd_l1_e3)),
                    floor_f: mean(floors.iter().map(|f| f.floor.f_first())),
                    floor_emd_e3: mean(floors.iter().map(|f| f.floor.emd_e3)),
                    boundary_edges: rows.iter().map(|r| r.topology.boundary_edges).sum(),
                    non_manifold_edges: rows.iter().map(|r| r.topology.non_manifold_edges).sum(),
                    watertight: rows.iter().filter(|r| r.topology.is_watertight()).count(),
                    encode_seconds: m(|r| r.encode_seconds),
                    decode_seconds: m(|r| r.decode_seconds),
                })
            })
            .collect()
    }
}

/// The diagnostics of one resolution over all meshes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ArtifactSummary {
    /// Grid resolution.
    pub res: u32,
    /// Meshes diagnosed.
    pub meshes: usize,
    /// Mean active voxels per mesh.
    pub active_voxels: f64,
    /// Flagged voxels over all voxels of all meshes (the paper's "percentage of samples").
    pub pooled: Shares,
    /// The mean of the per-mesh shares (every shape weighs the same).
    pub mean: Shares,
    /// Meshes with at least one voxel of each kind.
    pub shapes_with: ShapeCounts,
}

/// TopoC, HighCurv and either, as shares in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Shares {
    /// TopoC share.
    pub topo_c: f64,
    /// HighCurv share.
    pub high_curv: f64,
    /// Share with either flag.
    pub any: f64,
}

/// Meshes with at least one flagged voxel, per flag.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct ShapeCounts {
    /// With a TopoC voxel.
    pub topo_c: usize,
    /// With a HighCurv voxel.
    pub high_curv: usize,
    /// With either.
    pub any: usize,
}

impl ArtifactSummary {
    /// One summary per resolution of `resolutions`, over the meshes' [`MeshInfo::artifacts`].
    pub fn of_all(resolutions: &[u32], meshes: &[MeshInfo]) -> Vec<ArtifactSummary> {
        resolutions
            .iter()
            .map(|&res| {
                let stats: Vec<&AmbiguityStats> =
                    meshes.iter().flat_map(|m| &m.artifacts).filter(|s| s.res == res).collect();
                let total: usize = stats.iter().map(|s| s.active_voxels).sum();
                let pooled = |f: fn(&AmbiguityStats) -> usize| {
                    if total == 0 {
                        0.0
                    } else {
                        stats.iter().map(|s| f(s)).sum::<usize>() as f64 / total as f64
                    }
                };
                let count =
                    |f: fn(&AmbiguityStats) -> usize| stats.iter().filter(|s| f(s) > 0).count();
                ArtifactSummary {
                    res,
                    meshes: stats.len(),
                    active_voxels: mean(stats.iter().map(|s| s.active_voxels as f64)),
                    pooled: Shares {
                        topo_c: pooled(|s| s.topo_c),
                        high_curv: pooled(|s| s.high_curv),
                        any: pooled(|s| s.any),
                    },
                    mean: Shares {
                        topo_c: mean(stats.iter().map(|s| s.topo_c_share)),
                        high_curv: mean(stats.iter().map(|s| s.high_curv_share)),
                        any: mean(stats.iter().map(|s| s.any_share)),
                    },
                    shapes_with: ShapeCounts {
                        topo_c: count(|s| s.topo_c),
                        high_curv: count(|s| s.high_curv),
                        any: count(|s| s.any),
                    },
                }
            })
            .collect()
    }
}

/// How far a token preset is from what its grid allows, on one mesh.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct P2sRatio {
    /// The mesh's file name.
    pub mesh: String,
    /// The token preset.
    pub preset: String,
    /// The grid-SDF preset at the same decode resolution.
    pub baseline: String,
    /// Mean p2s of the preset over that of the baseline. Best: 1 (or below).
    pub ratio: f64,
}

/// Every (mesh, token preset) whose decode resolution has a grid-SDF row on the same mesh.
pub fn p2s_ratios(runs: &[PresetRun]) -> Vec<P2sRatio> {
    runs.iter()
        .filter(|r| r.kind != PresetKind::GridSdf)
        .filter_map(|r| {
            let base = runs
                .iter()
                .find(|b| b.kind == PresetKind::GridSdf && b.mesh == r.mesh && b.res == r.res)?;
            Some(P2sRatio {
                mesh: r.mesh.clone(),
                preset: r.preset.clone(),
                baseline: base.preset.clone(),
                ratio: r.scores.p2s_mean_e3 / base.scores.p2s_mean_e3,
            })
        })
        .collect()
}
