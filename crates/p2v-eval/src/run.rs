//! One preset on one mesh: encode, decode, compare with the input (normalized frame), time each
//! step.
//!
//! Pivot presets go through [`p2v_core::encode::encode_with`] and
//! [`p2v_core::decode::decode_with`]; `grid-sdf-R` computes exact signed distances on the
//! active cells of `pivot-R` ([`grid_sdf_field`]) and runs the same marching cubes. Its
//! "encode" is active voxels + BVH + winding tree + corner distances, its "decode" the marching
//! cubes: the split a tokenizer would have if it stored the corner values.

use std::time::Instant;

use p2v_core::decode::mc::{drop_unsupported, sparse_mc};
use p2v_core::eval::diagnostics::AmbiguityStats;
use p2v_core::eval::grid_sdf::grid_sdf_field;
use p2v_core::eval::metrics::{MetricOptions, compare_meshes};
use p2v_core::geom::active::ActiveVoxels;
use p2v_core::geom::closest::MeshBvh;
use p2v_core::geom::grid::Grid;
use p2v_core::geom::winding::WindingTree;
use p2v_core::{DecodeOptions, EncodeOptions, Stages, decode::decode_with, encode::encode_with};
use p2v_core::{Error, Normalization, Result, Topology, TriMesh};
use serde::Serialize;

use crate::preset::{EvalPreset, PresetKind};
use crate::scores::Scores;

/// A mesh that was evaluated: its size, floor and diagnostics.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MeshInfo {
    /// The file's name.
    pub file: String,
    /// Triangles after clean-up.
    pub triangles: usize,
    /// Vertices after clean-up.
    pub vertices: usize,
    /// The normalization every row of this mesh is measured in.
    pub normalization: Normalization,
    /// The input against an independent resample of itself.
    pub floor: Scores,
    /// Ambiguity diagnostics per resolution of [`crate::dataset::ReportOptions::analyze_res`].
    pub artifacts: Vec<AmbiguityStats>,
    /// Seconds to load and clean the file.
    pub load_seconds: f64,
}

/// A preset's result on one mesh: one row of `results.csv`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PresetRun {
    /// The mesh's file name.
    pub mesh: String,
    /// The preset's name.
    pub preset: String,
    /// The preset's family.
    pub kind: PresetKind,
    /// Decode grid resolution.
    pub res: u32,
    /// Primitives stored: pivot tokens, or SDF values (distinct corners of the active cells) for
    /// `grid-sdf`.
    pub tokens: usize,
    /// Numbers per primitive: 4 for a token, 1 for an SDF value.
    pub dim: u32,
    /// Active cells behind the primitives (at every level).
    pub cells: usize,
    /// Cells added by crack closing.
    pub grown_cells: usize,
    /// The decoded mesh against the input.
    pub scores: Scores,
    /// The decoded mesh's topology (boundary edges best 0).
    pub topology: Topology,
    /// Seconds to make the primitives from the clean input mesh.
    pub encode_seconds: f64,
    /// Seconds to make the mesh from the primitives.
    pub decode_seconds: f64,
    /// Seconds for the metrics of this row.
    pub metrics_seconds: f64,
}

/// Runs `preset` on `mesh` (clean, input frame) whose normalized copy is `unit` (default
/// margin), and compares the decoded mesh with `unit`.
pub fn run_preset(
    name: &str,
    mesh: &TriMesh,
    unit: &TriMesh,
    preset: &EvalPreset,
    metrics: &MetricOptions,
) -> Result<PresetRun> {
    let decoded = match preset {
        EvalPreset::Tokens(p) => {
            let opts = EncodeOptions { preset: p.clone(), ..EncodeOptions::default() };
            let t = Instant::now();
            let encoded = encode_with(mesh, &opts, None, &mut Stages::default())?;
            let encode_seconds = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let dopts = DecodeOptions { normalized: true, ..DecodeOptions::default() };
            let d = decode_with(&encoded.tokens, &dopts, &mut Stages::default())?;
            Decoded {
                mesh: d.mesh,
                tokens: encoded.tokens.len(),
                cells: encoded.active_voxels.iter().sum(),
                grown_cells: d.field.grown_cells,
                encode_seconds,
                decode_seconds: t.elapsed().as_secs_f64(),
            }
        }
        EvalPreset::GridSdf { res } => grid_sdf(unit, Grid::new(*res)?)?,
    };
    let t = Instant::now();
    let comparison = compare_meshes(unit, &decoded.mesh, metrics)?;
    Ok(PresetRun {
        mesh: name.to_string(),
        preset: preset.name(),
        kind: preset.kind(),
        res: preset.decode_res(),
        tokens: decoded.tokens,
        dim: preset.dim(),
        cells: decoded.cells,
        grown_cells: decoded.grown_cells,
        scores: Scores::from_comparison(&comparison),
        topology: comparison.topology.unwrap_or_else(|| decoded.mesh.topology()),
        encode_seconds: decoded.encode_seconds,
        decode_seconds: decoded.decode_seconds,
        metrics_seconds: t.elapsed().as_secs_f64(),
    })
}

/// A decoded mesh (normalized frame) and what it took.
struct Decoded {
    mesh: TriMesh,
    tokens: usize,
    cells: usize,
    grown_cells: usize,
    encode_seconds: f64,
    decode_seconds: f64,
}

/// The grid-SDF baseline on `unit` (normalized frame).
fn grid_sdf(unit: &TriMesh, grid: Grid) -> Result<Decoded> {
    let t = Instant::now();
    let active = ActiveVoxels::find(unit, grid);
    let (bvh, winding) = rayon::join(|| MeshBvh::build(unit), || WindingTree::build(unit));
    let field = grid_sdf_field(&active, &bvh, &winding);
    let encode_seconds = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mesh = drop_unsupported(&sparse_mc(&field), &field).0;
    let decode_seconds = t.elapsed().as_secs_f64();
    if mesh.triangles.is_empty() {
        return Err(Error::mesh("the grid-SDF field has no surface"));
    }
    // The stored values: the corners of the active cells, not those crack closing added.
    let mut corners: Vec<u32> = field
        .cell_vertices
        .iter()
        .zip(&field.covered)
        .filter(|(_, covered)| **covered)
        .flat_map(|(v, _)| *v)
        .collect();
    corners.sort_unstable();
    corners.dedup();
    Ok(Decoded {
        mesh,
        tokens: corners.len(),
        cells: active.len(),
        grown_cells: field.stats.grown_cells,
        encode_seconds,
        decode_seconds,
    })
}
