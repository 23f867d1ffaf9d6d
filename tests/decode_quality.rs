//! The decoder on the real watertight meshes: closed output, the topology of the exact-SDF
//! decode of the same cells, and a point-to-surface error within a named factor of it.

use p2v_core::eval::grid_sdf::grid_sdf_mesh;
use p2v_core::eval::metrics::{p2s_to_mesh, sample_surface};
use p2v_core::geom::active::ActiveVoxels;
use p2v_core::geom::closest::MeshBvh;
use p2v_core::geom::grid::Grid;
use p2v_core::geom::normalize::Normalization;
use p2v_core::geom::winding::WindingTree;
use p2v_core::{
    DecodeOptions, EncodeOptions, Preset, Stages, decode::decode_with, encode::encode_with,
};
use p2v_tests::{WATERTIGHT, load, p2s};
use rayon::prelude::*;

/// Samples per side for p2s: enough for a mean stable to a few percent.
const P2S_SAMPLES: usize = 20_000;
/// Pivot tokens may be this much worse than exact signed distances on the same cells (mean
/// p2s): feasibility moves some pivots off their tangent plane. Measured: 0.79–1.12.
const P2S_FACTOR: f64 = 1.25;
/// The resolution resolves a mesh's features when the exact-SDF decode keeps every input sample
/// within this many voxels; otherwise (thin walls below a voxel) decoders lose different parts
/// of them and their topologies need not agree.
const RESOLVED_VOXELS: f64 = 1.0;

struct Row {
    name: &'static str,
    tokens: usize,
    grown: usize,
    input: (usize, usize, usize, i64),
    pivot: (usize, usize, usize, i64),
    sdf: (usize, usize, usize, i64),
    p2s_pivot: f64,
    p2s_sdf: f64,
    sdf_worst_voxels: f64,
}

/// The largest distance from samples of `input` to `decoded`, normalized units.
fn worst_miss(input: &p2v_core::TriMesh, decoded: &p2v_core::TriMesh) -> f64 {
    let samples = sample_surface(input, P2S_SAMPLES, 11).expect("samples");
    p2s_to_mesh(&samples, &MeshBvh::build(decoded)).expect("p2s").max
}

fn check_resolution(res: u32) {
    let rows: Vec<Row> = WATERTIGHT
        .par_iter()
        .map(|&name| {
            let mesh = load(name);
            let opts = EncodeOptions { preset: Preset::Pivot { res }, ..EncodeOptions::default() };
            let encoded = encode_with(&mesh, &opts, None, &mut Stages::default()).expect("encode");
            let dopts = DecodeOptions { normalized: true, ..DecodeOptions::default() };
            let decoded =
                decode_with(&encoded.tokens, &dopts, &mut Stages::default()).expect("decode");

            let unit = Normalization::fit(&mesh, opts.margin).expect("fit").apply(&mesh);
            let active = ActiveVoxels::find(&unit, Grid::new(res).expect("grid"));
            let bvh = MeshBvh::build(&unit);
            let sdf = grid_sdf_mesh(&active, &bvh, &WindingTree::build(&unit));
            let t = |m: &p2v_core::TriMesh| {
                let t = m.topology();
                (t.boundary_edges, t.non_manifold_edges, t.components, t.euler)
            };
            Row {
                name,
                input: t(&mesh),
                tokens: encoded.tokens.len(),
                grown: decoded.field.grown_cells,
                pivot: t(&decoded.mesh),
                sdf: t(&sdf),
                p2s_pivot: p2s(&unit, &decoded.mesh, P2S_SAMPLES),
                p2s_sdf: p2s(&unit, &sdf, P2S_SAMPLES),
                sdf_worst_voxels: worst_miss(&unit, &sdf) * f64::from(res),
            }
        })
        .collect();
    println!(
        "res {res}: mesh, tokens, grown cells, (boundary, non-manifold, components, euler) pivot | sdf, p2s mean pivot | sdf (x1e-3), ratio"
    );
    let mut failures = Vec::new();
    for r in &rows {
        let ratio = r.p2s_pivot / r.p2s_sdf;
        println!(
            "  {:<15} {:>8} {:>6} {:?} | {:?} | {:?}  {:.4} | {:.4}  {ratio:.3}",
            r.name,
            r.tokens,
            r.grown,
            r.input,
            r.pivot,
            r.sdf,
            r.p2s_pivot * 1e3,
            r.p2s_sdf * 1e3
        );
        if r.pivot.0 != 0 || r.pivot.1 != 0 {
            failures.push(format!(
                "{}: {} boundary, {} non-manifold edges",
                r.name, r.pivot.0, r.pivot.1
            ));
        }
        if r.sdf_worst_voxels > RESOLVED_VOXELS {
            println!(
                "  {:<15} unresolved at {res}: the exact-SDF decode misses the input by {:.2} voxels",
                r.name, r.sdf_worst_voxels
            );
        } else if (r.pivot.2, r.pivot.3) != (r.sdf.2, r.sdf.3) {
            failures.push(format!(
                "{}: components/euler {:?} vs exact SDF {:?}",
                r.name, r.pivot, r.sdf
            ));
        }
        if ratio > P2S_FACTOR {
            failures.push(format!("{}: p2s {ratio:.3}x the exact-SDF decode", r.name));
        }
    }
    assert!(failures.is_empty(), "at {res}: {failures:#?}");
}

#[test]
fn watertight_meshes_decode_closed_and_close_to_exact_sdf_at_128() {
    check_resolution(128);
}

#[test]
fn watertight_meshes_decode_closed_and_close_to_exact_sdf_at_256() {
    check_resolution(256);
}
