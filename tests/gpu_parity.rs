//! The GPU decoder (`p2v-gpu`; lavapipe in CI) against the CPU decoder, its reference: every
//! WGSL stage against its CPU twin, and whole decodes on the real meshes.
//!
//! Without a Vulkan adapter these tests skip with a message, unless `P2V_REQUIRE_GPU=1`
//! (CI), where they fail.

use p2v_core::decode::field::{CrackRule, FieldOptions, FieldStats, ZERO_SNAP, average_field};
use p2v_core::decode::lift::{lift, lift_tokens};
use p2v_core::geom::grid::Grid;
use p2v_core::{
    DecodeOptions, Decoded, EncodeOptions, Preset, Stages, decode::decode_with, encode::encode_with,
};
use p2v_core::{TokenSet, TriMesh};
use p2v_gpu::decode::{device_field, device_token_planes};
use p2v_gpu::shaders::{PLANE_FACTOR, PLANE_MOVED, PLANE_UNCERTAIN, PLANE_VALID};
use p2v_gpu::{Gpu, GpuStats, VALUE_MARGIN_ULPS};
use p2v_tests::{WATERTIGHT, load};
use rayon::prelude::*;

/// Token presets whose GPU decode must equal the CPU decode on every watertight mesh (issue 5).
/// pyramid-512 decodes tokens of levels 128 and 256 lifted onto the 512 grid (factors 4 and 2)
/// beside tokens of level 512; where its CPU decode is not watertight (a seam on fandisk),
/// parity still asks the GPU for the same mesh.
const PARITY_PRESETS: &[&str] = &["pivot-256", "pivot-512", "pyramid-512"];

/// Largest distance of a GPU vertex from the CPU's, in decode cells. A vertex sits at
/// `t = fa / (fa - fb)` along its grid edge; the device's values differ from the CPU's by a few
/// `f32` ulps of `h` (measured by `gpu_stages_match_their_cpu_twins`), and `t` magnifies that
/// by `h / |fa - fb|`, which crossing edges keep below about 1e3 (both ends lie outside the
/// snap band of `1e-4 h`). 1e-3 of a cell is 1e-6 of the unit cube at 1024, far below the
/// decoder's error (p2s ~1e-4).
const POSITION_TOL_CELLS: f32 = 1e-3;

/// Bytes per storage binding on lavapipe by default: the pyramid-1024 test decodes within it.
const LAVAPIPE_BINDING: u64 = 128 << 20;

/// A binding budget small enough to cut a 256 decode into several slabs.
const SMALL_BINDING: u64 = 2 << 20;

/// The GPU for these tests, or `None` (with a message) when none exists and none is required.
fn gpu() -> Option<Gpu> {
    let gpu = p2v_gpu::test_gpu().unwrap_or_else(|e| panic!("{e}"));
    if gpu.is_none() {
        eprintln!("skipped: no Vulkan adapter (set P2V_REQUIRE_GPU=1 to fail instead)");
    }
    gpu
}

fn tokens(name: &str, preset: &str) -> TokenSet {
    let preset = preset.parse::<Preset>().expect("preset");
    let opts = EncodeOptions { preset, ..EncodeOptions::default() };
    encode_with(&load(name), &opts, None, &mut Stages::default()).expect("encode").tokens
}

/// The largest vertex distance (normalized units) when the meshes have the same vertices and
/// the same triangles (each rotated to start at its smallest index, then sorted), else what
/// differs.
fn compare(cpu: &TriMesh, gpu: &TriMesh) -> Result<f32, String> {
    if cpu.positions.len() != gpu.positions.len() || cpu.triangles.len() != gpu.triangles.len() {
        return Err(format!(
            "{} vertices and {} triangles on the CPU, {} and {} on the GPU",
            cpu.positions.len(),
            cpu.triangles.len(),
            gpu.positions.len(),
            gpu.triangles.len()
        ));
    }
    let canonical = |m: &TriMesh| {
        let mut t: Vec<[u32; 3]> = m
            .triangles
            .iter()
            .map(|t| {
                let r = (0..3).min_by_key(|&i| t[i]).unwrap_or(0);
                [t[r], t[(r + 1) % 3], t[(r + 2) % 3]]
            })
            .collect();
        t.sort_unstable();
        t
    };
    if canonical(cpu) != canonical(gpu) {
        return Err("same counts, different connectivity".into());
    }
    Ok(cpu
        .positions
        .iter()
        .zip(&gpu.positions)
        .map(|(a, b)| (*a - *b).abs().max_element())
        .fold(0.0, f32::max))
}

/// What [`parity`] found when the decodes agree.
struct Agreement {
    /// The GPU decoder's statistics.
    gpu: GpuStats,
    /// The field's statistics (equal on both devices).
    field: FieldStats,
    /// Boundary edges of the mesh (equal on both devices: same connectivity).
    boundary_edges: usize,
    /// Largest distance of a GPU vertex from the CPU's, in decode cells.
    worst: f32,
}

/// Decodes `tokens` on both devices with `opts`; a description of any difference, else what
/// they agree on.
fn parity(gpu: &Gpu, tokens: &TokenSet, opts: &DecodeOptions) -> Result<Agreement, String> {
    let cpu = decode_with(tokens, opts, &mut Stages::default()).map_err(|e| format!("cpu: {e}"))?;
    let (g, stats): (Decoded, GpuStats) =
        p2v_gpu::decode::decode(gpu, tokens, opts, &mut Stages::default())
            .map_err(|e| format!("gpu: {e}"))?;
    if (cpu.field, cpu.degenerate_tokens) != (g.field, g.degenerate_tokens) {
        return Err(format!(
            "statistics differ: {:?} / {} on the CPU, {:?} / {} on the GPU",
            cpu.field, cpu.degenerate_tokens, g.field, g.degenerate_tokens
        ));
    }
    let cell = if opts.normalized {
        1.0 / cpu.res as f32
    } else {
        (1.0 / (f64::from(cpu.res) * tokens.meta.normalization.scale)) as f32
    };
    let worst = compare(&cpu.mesh, &g.mesh)? / cell;
    if worst > POSITION_TOL_CELLS {
        return Err(format!("a vertex is {worst:.2e} cells from the CPU's"));
    }
    Ok(Agreement {
        gpu: stats,
        field: g.field,
        boundary_edges: g.mesh.topology().boundary_edges,
        worst,
    })
}

#[test]
fn gpu_decode_equals_cpu_decode_on_every_watertight_mesh() {
    let Some(gpu) = gpu() else { return };
    let mut failures = Vec::new();
    for &preset in PARITY_PRESETS {
        let sets: Vec<TokenSet> = WATERTIGHT.par_iter().map(|&name| tokens(name, preset)).collect();
        println!(
            "{preset}: mesh, tokens, slabs, tokens and vertices re-made on the host, vertices fixed and cells grown by crack closing, boundary edges, worst vertex (cells)"
        );
        for (name, t) in WATERTIGHT.iter().zip(&sets) {
            let opts = DecodeOptions { normalized: true, ..DecodeOptions::default() };
            match parity(&gpu, t, &opts) {
                Ok(a) => println!(
                    "  {name:<15} {:>8} {} {:>5} {:>5} {:>5} {:>5} {:>5} {:.2e}",
                    t.len(),
                    a.gpu.slabs,
                    a.gpu.tokens_rechecked,
                    a.gpu.vertices_rechecked,
                    a.field.fixed_vertices,
                    a.field.grown_cells,
                    a.boundary_edges,
                    a.worst
                ),
                Err(e) => failures.push(format!("{name} {preset}: {e}")),
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn gpu_decode_options_match_cpu() {
    let Some(gpu) = gpu() else { return };
    let t = tokens("fandisk.obj", "pivot-128");
    let base = DecodeOptions::default();
    let variants = [
        ("input frame", base),
        ("lifted to 256", DecodeOptions { res: Some(256), normalized: true, ..base }),
        (
            "plain average",
            DecodeOptions {
                normalized: true,
                field: FieldOptions {
                    averaging: p2v_core::decode::field::Averaging::Plain,
                    ..FieldOptions::default()
                },
                ..base
            },
        ),
        (
            "no crack closing",
            DecodeOptions {
                normalized: true,
                field: FieldOptions { cracks: CrackRule::Off, ..FieldOptions::default() },
                ..base
            },
        ),
        (
            "sign fixes and growth",
            DecodeOptions {
                normalized: true,
                field: FieldOptions { cracks: CrackRule::FixSigns, ..FieldOptions::default() },
                ..base
            },
        ),
        (
            "cracks closed by growth only",
            DecodeOptions {
                normalized: true,
                field: FieldOptions { cracks: CrackRule::Grow, ..FieldOptions::default() },
                ..base
            },
        ),
    ];
    let failures: Vec<String> = variants
        .iter()
        .filter_map(|(what, opts)| parity(&gpu, &t, opts).err().map(|e| format!("{what}: {e}")))
        .collect();
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Holes closed (`--close-holes`) on tokens with holes in their shell, as a model predicts
/// them: every 7th token of fandisk at pivot-128 dropped.
#[test]
fn gpu_decode_with_holes_closed_matches_cpu() {
    let Some(gpu) = gpu() else { return };
    let mut t = tokens("fandisk.obj", "pivot-128");
    let keep = |i: &usize| i % 7 != 3;
    t.pivots = t.pivots.iter().enumerate().filter(|(i, _)| keep(i)).map(|e| *e.1).collect();
    t.signs = t.signs.iter().enumerate().filter(|(i, _)| keep(i)).map(|e| *e.1).collect();
    t.levels = t.levels.iter().enumerate().filter(|(i, _)| keep(i)).map(|e| *e.1).collect();
    let field = FieldOptions { close_holes: true, ..FieldOptions::default() };
    let opts = DecodeOptions { normalized: true, field, ..DecodeOptions::default() };
    let a = parity(&gpu, &t, &opts).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(a.boundary_edges, 0);
}

#[test]
fn gpu_decode_in_slabs_equals_cpu_decode() {
    let Some(mut gpu) = gpu() else { return };
    gpu.set_binding_limit(SMALL_BINDING);
    for name in ["fandisk.obj", "rocker-arm.obj"] {
        let t = tokens(name, "pivot-256");
        let opts = DecodeOptions { normalized: true, ..DecodeOptions::default() };
        let a = parity(&gpu, &t, &opts).unwrap_or_else(|e| panic!("{name}: {e}"));
        println!("{name} at 256 in {} slabs: worst vertex {:.2e} cells", a.gpu.slabs, a.worst);
        assert!(a.gpu.slabs > 2, "{name}: only {} slabs", a.gpu.slabs);
    }
}

#[test]
fn gpu_decodes_igea_pyramid_1024_within_the_lavapipe_binding_limit() {
    let Some(mut gpu) = gpu() else { return };
    gpu.set_binding_limit(gpu.binding_limit().min(LAVAPIPE_BINDING));
    let t = tokens("igea.ply", "pyramid-1024");
    let opts = DecodeOptions { normalized: true, ..DecodeOptions::default() };
    let a = parity(&gpu, &t, &opts).unwrap_or_else(|e| panic!("{e}"));
    println!(
        "igea pyramid-1024: {} tokens in {} slabs of at most {} MiB per binding, {} boundary edges, worst vertex {:.2e} cells",
        t.len(),
        a.gpu.slabs,
        gpu.binding_limit() >> 20,
        a.boundary_edges,
        a.worst
    );
    assert!(a.gpu.slabs > 1, "pyramid-1024 fits one slab: the test no longer shows chunking");
}

#[test]
fn gpu_decode_errors_match_cpu() {
    let Some(gpu) = gpu() else { return };
    let good = tokens("spot.obj", "pivot-32");
    let mut twice = good.clone();
    twice.pivots.push(good.pivots[0]);
    twice.signs.push(good.signs[0]);
    twice.levels.push(good.levels[0]);
    let mut empty = good.clone();
    empty.pivots.clear();
    empty.signs.clear();
    empty.levels.clear();
    let cases = [
        ("a cell covered twice", &twice, DecodeOptions::default()),
        ("no tokens", &empty, DecodeOptions::default()),
        (
            "a resolution the levels do not divide",
            &good,
            DecodeOptions { res: Some(48), ..Default::default() },
        ),
    ];
    for (what, t, opts) in cases {
        let cpu = decode_with(t, &opts, &mut Stages::default()).expect_err(what);
        let g = p2v_gpu::decode::decode(&gpu, t, &opts, &mut Stages::default()).expect_err(what);
        assert_eq!((cpu.kind(), cpu.to_string()), (g.kind(), g.to_string()), "{what}");
    }
}

/// Each stage on the device against its CPU twin: `lift_tokens.wgsl` (decisions equal where
/// not flagged, planes to rounding), `lift_cells.wgsl` (through the field's vertices), and
/// `average_field.wgsl` (same vertices, values within the margin the host's re-check
/// assumes, and the same sign wherever the device did not flag the value). On tokens at their
/// own level, tokens lifted to twice it, and a pyramid (factors 4, 2 and 1 in one decode).
#[test]
fn gpu_stages_match_their_cpu_twins() {
    let Some(gpu) = gpu() else { return };
    for (name, preset, res) in [
        ("spot.obj", "pivot-128", 128),
        ("ADIS16480.STL", "pivot-128", 256),
        ("igea.ply", "pivot-256", 256),
        ("spot.obj", "pyramid-512", 512),
    ] {
        let t = tokens(name, preset);
        let grid = Grid::new(res).expect("grid");
        let cpu = lift_tokens(&t, grid).expect("cpu planes");
        let device = device_token_planes(&gpu, &t, grid).expect("gpu planes");
        let (mut flagged, mut normal_err, mut value_err) = (0, 0.0f32, 0.0f32);
        for (c, g) in cpu.iter().zip(&device) {
            if g.flags & PLANE_UNCERTAIN != 0 {
                flagged += 1;
                continue;
            }
            let c =
                c.as_ref().unwrap_or_else(|| panic!("{name}: a degenerate token was not flagged"));
            assert_eq!(g.flags & PLANE_VALID, PLANE_VALID);
            assert_eq!(g.cell, c.cell.to_array(), "{name}: voxel");
            assert_eq!(g.flags & PLANE_FACTOR, c.factor, "{name}: factor");
            assert_eq!(g.flags & PLANE_MOVED != 0, c.moved, "{name}: moved");
            let n = p2v_core::glam::Vec3::from_array(g.normal);
            normal_err = normal_err.max((n - c.normal).abs().max_element());
            value_err = value_err.max((g.center_value - c.center_value).abs());
        }
        let level_h = 1.0 / t.meta.r_max as f32;
        println!(
            "{name} {preset}: {flagged} of {} tokens flagged; normals within {normal_err:.1e}, centre values within {:.1e} h",
            t.len(),
            value_err / level_h
        );

        let opts = DecodeOptions { res: Some(res), ..DecodeOptions::default() };
        let field = average_field(&lift(&t, grid).expect("lift"), grid, &FieldOptions::default());
        let (keys, values) = device_field(&gpu, &t, &opts).expect("gpu field");
        assert_eq!(keys, field.vertices, "{name}: vertices");
        let h = grid.h() as f32;
        // The coarsest level has the largest factor (as `max_factor` in p2v-gpu's decode).
        let factor = (res / t.meta.levels[0]) as f32;
        let margin = VALUE_MARGIN_ULPS * f32::EPSILON * (factor + 1.0) * h;
        let (mut worst, mut near) = (0.0f32, 0);
        for (&c, &g) in field.values.iter().zip(&values) {
            let near_snap = (g.abs() - ZERO_SNAP * h).abs() <= margin;
            near += usize::from(near_snap);
            if !near_snap {
                assert_eq!(c < 0.0, g < 0.0, "{name}: a sign differs outside the margin");
                if (c == 0.0) == (g == 0.0) {
                    worst = worst.max((c - g).abs());
                }
            }
        }
        let ulps = worst / (f32::EPSILON * (factor + 1.0) * h);
        println!(
            "  field: {} vertices, {near} within the margin of the snap; values within {ulps:.1} of the margin's {VALUE_MARGIN_ULPS} ulps",
            keys.len()
        );
        assert!(ulps * 4.0 < VALUE_MARGIN_ULPS, "{name}: values differ by {ulps} ulps");
    }
}
