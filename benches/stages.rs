//! Criterion benchmarks of each pipeline stage on real meshes, ids sized by resolution.
//!
//! `cargo bench -p p2v-benches` (set `P2V_BENCH_MESH=name` to bench another shared mesh; the
//! default is igea.ply, 268k triangles); `cargo bench -p p2v-benches -- pyramid` for the
//! pyramid-512 stages alone.

use criterion::{BatchSize, BenchmarkId, Criterion, criterion_group, criterion_main};
use p2v_benches::mesh_name;
use p2v_core::decode::crossing::{TokenGrid, crossing_cells};
use p2v_core::decode::field::{FieldOptions, crossing_field, vertex_field};
use p2v_core::decode::lift::{lift, lift_tokens};
use p2v_core::decode::mc::sparse_mc;
use p2v_core::encode::pivot::{MeshQueries, PivotOptions, PlaneRule, compute_pivots};
use p2v_core::encode::pyramid::{
    PyramidOptions, active_blocks, error_scores, paper_scores, pivots_in_blocks, score_samples,
};
use p2v_core::encode::sign::Pseudonormals;
use p2v_core::eval::diagnostics::{DiagnosticOptions, ambiguity};
use p2v_core::eval::metrics::{MetricOptions, compare_meshes};
use p2v_core::geom::active::ActiveVoxels;
use p2v_core::geom::closest::MeshBvh;
use p2v_core::geom::grid::Grid;
use p2v_core::geom::normalize::{DEFAULT_MARGIN, Normalization};
use p2v_core::{
    DecodeOptions, EncodeOptions, Preset, Stages, decode::decode_with, encode::encode_with,
};
use p2v_tests::load;

fn stages(c: &mut Criterion) {
    let name = mesh_name();
    let mesh = load(&name);
    let unit = Normalization::fit(&mesh, DEFAULT_MARGIN).expect("fit").apply(&mesh);
    let mut g = c.benchmark_group(format!("encode/{name}"));
    g.sample_size(10);
    g.bench_function("pseudonormals", |b| b.iter(|| Pseudonormals::new(&unit)));
    let normals = Pseudonormals::new(&unit);
    for res in [256u32, 512] {
        let grid = Grid::new(res).expect("grid");
        g.bench_with_input(BenchmarkId::new("active_voxels", res), &grid, |b, &grid| {
            b.iter(|| ActiveVoxels::find(&unit, grid))
        });
        let active = ActiveVoxels::find(&unit, grid);
        g.bench_with_input(BenchmarkId::new("pivots", res), &active, |b, active| {
            b.iter(|| compute_pivots(&unit, active, &normals, &PivotOptions::default()))
        });
        let opts = EncodeOptions { preset: Preset::Pivot { res }, ..EncodeOptions::default() };
        g.bench_with_input(BenchmarkId::new("total", res), &opts, |b, opts| {
            b.iter(|| encode_with(&mesh, opts, None, &mut Stages::default()).expect("encode"))
        });
    }
    g.finish();

    let mut g = c.benchmark_group(format!("decode/{name}"));
    g.sample_size(10);
    for res in [256u32, 512] {
        let opts = EncodeOptions { preset: Preset::Pivot { res }, ..EncodeOptions::default() };
        let tokens =
            encode_with(&mesh, &opts, None, &mut Stages::default()).expect("encode").tokens;
        let grid = Grid::new(res).expect("grid");
        g.bench_with_input(BenchmarkId::new("lift", res), &tokens, |b, t| {
            b.iter(|| lift(t, grid).expect("lift"))
        });
        let lifted = lift(&tokens, grid).expect("lift");
        g.bench_with_input(BenchmarkId::new("field", res), &lifted, |b, l| {
            b.iter_batched(
                || l.clone(),
                |l| vertex_field(l, grid, &FieldOptions::default()),
                BatchSize::LargeInput,
            )
        });
        let field = vertex_field(lifted, grid, &FieldOptions::default());
        g.bench_with_input(BenchmarkId::new("marching_cubes", res), &field, |b, f| {
            b.iter(|| sparse_mc(f))
        });
        g.bench_with_input(BenchmarkId::new("total", res), &tokens, |b, t| {
            b.iter(|| {
                decode_with(t, &DecodeOptions::default(), &mut Stages::default()).expect("decode")
            })
        });
    }
    g.finish();
}

/// The pyramid-512 encode stages (coarse pivots, scores, pivots of the finer levels in their own
/// blocks) and the decode stages of its tokens on the 512 grid.
fn pyramid(c: &mut Criterion) {
    let name = mesh_name();
    let mesh = load(&name);
    let unit = Normalization::fit(&mesh, DEFAULT_MARGIN).expect("fit").apply(&mesh);
    let normals = Pseudonormals::new(&unit);
    let opts = EncodeOptions {
        preset: "pyramid-512".parse().expect("preset"),
        ..EncodeOptions::default()
    };
    let encoded = encode_with(&mesh, &opts, None, &mut Stages::default()).expect("encode");
    let map = encoded.tokens.block_map.clone().expect("a pyramid has a block map");
    let mut g = c.benchmark_group(format!("pyramid-512/{name}"));
    g.sample_size(10);
    let coarse_grid = Grid::new(128).expect("grid");
    let coarse_opts = PivotOptions { plane: PlaneRule::PatchFit, ..PivotOptions::default() };
    let active = ActiveVoxels::find(&unit, coarse_grid);
    g.bench_function("coarse_pivots", |b| {
        b.iter(|| compute_pivots(&unit, &active, &normals, &coarse_opts))
    });
    let coarse = compute_pivots(&unit, &active, &normals, &coarse_opts);
    let samples = score_samples(&unit, &PyramidOptions::default()).expect("samples");
    let blocks = active_blocks(&coarse.keys, 128, 16);
    g.bench_function("error_scores", |b| b.iter(|| error_scores(&samples, &coarse, 16, &blocks)));
    g.bench_function("paper_scores", |b| {
        b.iter(|| {
            paper_scores(&unit, &samples, coarse_grid, 16, &blocks, &PyramidOptions::default())
        })
    });
    for (level, res) in [(1u8, 256u32), (2, 512)] {
        let grid = Grid::new(res).expect("grid");
        let level_opts = if res < 512 { coarse_opts } else { PivotOptions::default() };
        g.bench_with_input(BenchmarkId::new("pivots_in_blocks", res), &grid, |b, &grid| {
            b.iter(|| {
                let mut m = map.clone();
                pivots_in_blocks(
                    &MeshQueries::new(&unit, &normals),
                    &normals,
                    grid,
                    &mut m,
                    level,
                    &level_opts,
                )
            })
        });
    }
    g.bench_function("encode_total", |b| {
        b.iter(|| encode_with(&mesh, &opts, None, &mut Stages::default()).expect("encode"))
    });
    // The decoder's stages (the crossing decode), and lifting every covered cell beside them.
    let tokens = encoded.tokens;
    let grid = Grid::new(512).expect("grid");
    let field_opts = FieldOptions::default();
    g.bench_function("lift", |b| {
        b.iter(|| {
            let planes = lift_tokens(&tokens, grid).expect("planes");
            TokenGrid::new(&tokens, &planes, grid).expect("grid").is_some()
        })
    });
    let planes = lift_tokens(&tokens, grid).expect("planes");
    let cells = TokenGrid::new(&tokens, &planes, grid).expect("grid").expect("a block map");
    g.bench_function("crossing_cells", |b| b.iter(|| crossing_cells(&cells, field_opts.averaging)));
    let crossing = crossing_cells(&cells, field_opts.averaging);
    g.bench_function("crossing_field", |b| {
        b.iter(|| {
            crossing_field(crossing.clone(), &cells, cells.covered_cells(), grid, &field_opts)
        })
    });
    let field = crossing_field(crossing, &cells, cells.covered_cells(), grid, &field_opts);
    g.bench_function("marching_cubes", |b| b.iter(|| sparse_mc(&field)));
    g.bench_function("lift_every_cell", |b| b.iter(|| lift(&tokens, grid).expect("lift")));
    let lifted = lift(&tokens, grid).expect("lift");
    g.bench_function("field_of_every_cell", |b| {
        b.iter_batched(
            || lifted.clone(),
            |l| vertex_field(l, grid, &field_opts),
            BatchSize::LargeInput,
        )
    });
    g.bench_function("decode_total", |b| {
        b.iter(|| {
            decode_with(&tokens, &DecodeOptions::default(), &mut Stages::default()).expect("decode")
        })
    });
    g.finish();
}

/// The evaluation at SPEC §6 sizes: metrics between the input and its pivot-256 decode (100k
/// samples per side), and the ambiguity diagnostics at 256.
fn evaluation(c: &mut Criterion) {
    let name = mesh_name();
    let mesh = load(&name);
    let unit = Normalization::fit(&mesh, DEFAULT_MARGIN).expect("fit").apply(&mesh);
    let opts = EncodeOptions { preset: Preset::Pivot { res: 256 }, ..EncodeOptions::default() };
    let tokens = encode_with(&mesh, &opts, None, &mut Stages::default()).expect("encode").tokens;
    let dopts = DecodeOptions { normalized: true, ..DecodeOptions::default() };
    let decoded = decode_with(&tokens, &dopts, &mut Stages::default()).expect("decode").mesh;
    let mut g = c.benchmark_group(format!("evaluate/{name}"));
    g.sample_size(10);
    let metrics = MetricOptions::default();
    g.bench_with_input(BenchmarkId::new("compare_meshes", metrics.samples), &metrics, |b, m| {
        b.iter(|| compare_meshes(&unit, &decoded, m).expect("metrics"))
    });
    let grid = Grid::new(256).expect("grid");
    let active = ActiveVoxels::find(&unit, grid);
    let (bvh, normals) = (MeshBvh::build(&unit), Pseudonormals::new(&unit));
    g.bench_with_input(BenchmarkId::new("diagnostics", 256), &active, |b, active| {
        b.iter(|| {
            ambiguity(&unit, active, &bvh, &normals, &DiagnosticOptions::default()).expect("flags")
        })
    });
    g.finish();
}

criterion_group!(benches, stages, pyramid, evaluation);
criterion_main!(benches);
