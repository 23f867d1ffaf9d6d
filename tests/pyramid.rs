//! The pyramid on the real watertight meshes (issues 3 and 19, SPEC §4): the budgeted
//! `pyramid-512` spends at most a fifth of the tokens of `pivot-512` and no more than
//! `pivot-256`, and has a lower p2s than `pivot-256` lifted to the same 512 grid; its decodes
//! are closed; the paper's shares (`pyramid-512-paper`) rank blocks better by the error score
//! than by the paper's; exact lifting, the `pivot-R` tokens when every block is at the top level,
//! and ratios that trade tokens for error.

use p2v_core::TriMesh;
use p2v_core::encode::pyramid::{PyramidOptions, Score};
use p2v_core::format::TokenSet;
use p2v_core::{
    DecodeOptions, EncodeOptions, Preset, Stages, decode::decode_with, encode::encode_with,
};
use p2v_tests::{WATERTIGHT, load, load_path, p2s};
use rayon::prelude::*;

/// Samples per side for p2s: enough for a mean stable to a few percent.
const P2S_SAMPLES: usize = 20_000;
/// Issue 19: the default pyramid has at most this share of the tokens of pivot-512.
const TOKEN_SHARE: f64 = 0.2;
/// The error score must do at least this well against the paper's score with the paper's
/// shares (p2s ratio per mesh): it is the default score because it is the better of the two
/// (measured 0.85–0.99).
const ERROR_VS_PAPER: f64 = 1.02;
/// Lifted corner values against the plane's own distances: `f32` sums of small numbers.
const LIFT_TOL: f64 = 1e-6;

fn tokens(mesh: &TriMesh, preset: Preset, score: Score) -> TokenSet {
    let opts = EncodeOptions {
        preset,
        pyramid: PyramidOptions { score, ..PyramidOptions::default() },
        ..EncodeOptions::default()
    };
    encode_with(mesh, &opts, None, &mut Stages::default()).expect("encode").tokens
}

/// The decoded mesh (normalized frame) at `res` (None: the tokens' own), with its boundary
/// and non-manifold edge counts.
fn decoded(tokens: &TokenSet, res: Option<u32>) -> (TriMesh, usize, usize) {
    let opts = DecodeOptions { res, normalized: true, ..DecodeOptions::default() };
    let mesh = decode_with(tokens, &opts, &mut Stages::default()).expect("decode").mesh;
    let t = mesh.topology();
    (mesh, t.boundary_edges, t.non_manifold_edges)
}

/// `mesh` in the normalized frame the encoder works in.
fn unit_frame(mesh: &TriMesh) -> TriMesh {
    p2v_core::Normalization::fit(mesh, p2v_core::geom::normalize::DEFAULT_MARGIN)
        .expect("fit")
        .apply(mesh)
}

fn preset(name: &str) -> Preset {
    name.parse().expect("preset")
}

struct Row {
    name: &'static str,
    pivot_512: usize,
    pivot_256: usize,
    p2s_256_at_512: f64,
    /// Per preset (pyramid-512; pyramid-512-paper with the error score, with the paper's):
    /// tokens, boundary + non-manifold edges, p2s.
    pyramid: [(usize, usize, f64); 3],
}

#[test]
fn issue_19_pyramid_512_beats_pivot_256_lifted_to_512_with_fewer_tokens() {
    let rows: Vec<Row> = WATERTIGHT
        .par_iter()
        .map(|&name| {
            let mesh = load(name);
            let unit = unit_frame(&mesh);
            let pivot_512 = tokens(&mesh, Preset::Pivot { res: 512 }, Score::Error).len();
            let uniform = tokens(&mesh, Preset::Pivot { res: 256 }, Score::Error);
            let p2s_256_at_512 = p2s(&unit, &decoded(&uniform, Some(512)).0, P2S_SAMPLES);
            let pyramid = [
                ("pyramid-512", Score::Error),
                ("pyramid-512-paper", Score::Error),
                ("pyramid-512-paper", Score::Paper),
            ]
            .map(|(p, score)| {
                let t = tokens(&mesh, preset(p), score);
                let (m, boundary, non_manifold) = decoded(&t, None);
                (t.len(), boundary + non_manifold, p2s(&unit, &m, P2S_SAMPLES))
            });
            Row { name, pivot_512, pivot_256: uniform.len(), p2s_256_at_512, pyramid }
        })
        .collect();
    println!(
        "mesh: tokens pivot-512, pivot-256, pyramid-512, paper shares; p2s x1e-3 pivot-256@512, pyramid-512, paper shares error | paper score"
    );
    let mut failures = Vec::new();
    for r in &rows {
        let [b, e, p] = r.pyramid;
        println!(
            "{:>14}: {:>7} {:>7} {:>7} {:>7}; {:.4} {:.4} {:.4} | {:.4}",
            r.name,
            r.pivot_512,
            r.pivot_256,
            b.0,
            e.0,
            r.p2s_256_at_512 * 1e3,
            b.2 * 1e3,
            e.2 * 1e3,
            p.2 * 1e3,
        );
        for (what, (_, open, _)) in [("pyramid-512", b), ("paper shares", e), ("paper score", p)] {
            if open > 0 {
                failures.push(format!("{}: {what} decode has {open} open edges", r.name));
            }
        }
        if b.0 as f64 > TOKEN_SHARE * r.pivot_512 as f64 || b.0 > r.pivot_256 {
            failures.push(format!(
                "{}: pyramid-512 has {} tokens; pivot-512 {}, pivot-256 {}",
                r.name, b.0, r.pivot_512, r.pivot_256
            ));
        }
        if b.2 >= r.p2s_256_at_512 {
            failures.push(format!(
                "{}: pyramid-512 p2s {:.4e} >= pivot-256 at 512 {:.4e}",
                r.name, b.2, r.p2s_256_at_512
            ));
        }
        if e.2 > ERROR_VS_PAPER * p.2 {
            failures.push(format!("{}: error score p2s {:.4e} > paper {:.4e}", r.name, e.2, p.2));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The closed corpus files of at least 1,000 triangles (MANIFEST.md): CAD parts, faceted
/// spheres and tori, overlapping bodies (`rabbit.obj`, whose inner walls every level drops).
fn closed_corpus_files() -> Vec<std::path::PathBuf> {
    let manifest = std::fs::read_to_string(p2v_tests::corpus_dir().join("MANIFEST.md"))
        .expect("corpus manifest");
    manifest
        .lines()
        .filter_map(|line| {
            let cols: Vec<&str> = line.split('|').map(str::trim).collect();
            let big = cols.get(3).and_then(|t| t.parse::<usize>().ok()).is_some_and(|t| t >= 1000);
            (cols.len() > 4 && cols[4] == "yes" && big)
                .then(|| p2v_tests::corpus_dir().join(cols[1]))
        })
        .collect()
}

/// The budget's share is of the tokens of pivot-512 itself (its active voxels counted per
/// block, less the inner walls the level below drops), not of `4 N₂₅₆`, with which round.stl
/// got 0.2052 of them. Meshes cleaned as the CLI cleans them. About 20 s in release.
#[test]
fn issue_19_the_default_budget_holds_on_the_closed_corpus() {
    let files = closed_corpus_files();
    assert!(files.len() >= 20, "only {} closed corpus files", files.len());
    let failures: Vec<String> = files
        .par_iter()
        .filter_map(|path| {
            let mesh = load_path(path);
            let count = |preset| tokens(&mesh, preset, Score::Error).len();
            let (pivot_512, pivot_256) =
                (count(Preset::Pivot { res: 512 }), count(Preset::Pivot { res: 256 }));
            let pyramid = count(preset("pyramid-512"));
            let name = path.file_name().expect("name").to_string_lossy();
            println!("{name}: pyramid-512 {pyramid}, pivot-512 {pivot_512}, pivot-256 {pivot_256}");
            (pyramid as f64 > TOKEN_SHARE * pivot_512 as f64 || pyramid > pivot_256).then(|| {
                format!(
                    "{name}: pyramid-512 {pyramid}, pivot-512 {pivot_512}, pivot-256 {pivot_256}"
                )
            })
        })
        .collect();
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Where the default budget loses to pivot-256 (torus.STL and round.stl: curved the same way
/// everywhere, with `N₂₅₆ ≈ N₅₁₂ / 4`, so that a fifth of pivot-512's tokens is 0.8 of
/// pivot-256's and a fifth of their surface must take the coarsest level), the budgeted
/// pyramid with as many tokens as pivot-256 has the lower p2s at 512 (`p2v rd`: 0.949× and
/// 0.597×; on every closed file of the corpus but rabbit.obj, whose inner walls rule its p2s,
/// 0.51–0.98×). 100,000 samples a side: torus's margin is 5 %.
#[test]
fn issue_19_at_pivot_256s_token_count_the_pyramid_has_the_lower_error() {
    let failures: Vec<String> = ["torus.STL", "round.stl"]
        .par_iter()
        .filter_map(|name| {
            let path = p2v_tests::corpus_dir().join(name);
            let mesh = load_path(&path);
            let unit = unit_frame(&mesh);
            let uniform = tokens(&mesh, Preset::Pivot { res: 256 }, Score::Error);
            let budget = p2v_core::format::Budget::Tokens(uniform.len() as u64);
            let levels = vec![128, 256, 512];
            let pyramid = tokens(&mesh, Preset::Budgeted { levels, budget }, Score::Error);
            let (at_512, open_uniform, _) = decoded(&uniform, Some(512));
            let (lifted, boundary, non_manifold) = decoded(&pyramid, None);
            let (p2s_256, p2s_pyramid) = (p2s(&unit, &at_512, 100_000), p2s(&unit, &lifted, 100_000));
            println!(
                "{name}: pivot-256 {} tokens, p2s {:.4e}; pyramid {} tokens, p2s {:.4e}",
                uniform.len(),
                p2s_256,
                pyramid.len(),
                p2s_pyramid
            );
            let fails = pyramid.len() > uniform.len()
                || p2s_pyramid >= p2s_256
                || boundary + non_manifold + open_uniform > 0;
            fails.then(|| {
                format!(
                    "{name}: pyramid {} tokens, p2s {p2s_pyramid:.4e}, {} open edges; pivot-256 {} tokens, p2s {p2s_256:.4e}",
                    pyramid.len(),
                    boundary + non_manifold,
                    uniform.len()
                )
            })
        })
        .collect();
    assert!(failures.is_empty(), "{failures:#?}");
}

fn custom(levels: &[u32], ratios: &[f64]) -> Preset {
    Preset::Pyramid { levels: levels.to_vec(), ratios: ratios.to_vec() }
}

#[test]
fn every_block_at_the_top_level_gives_the_pivot_tokens_and_mesh() {
    for name in ["spot.obj", "fandisk.obj"] {
        let mesh = load(name);
        let pivot = tokens(&mesh, Preset::Pivot { res: 128 }, Score::Error);
        let pyramid = tokens(&mesh, custom(&[32, 64, 128], &[0.0, 0.0, 1.0]), Score::Error);
        assert_eq!(pyramid.pivots, pivot.pivots, "{name}");
        assert_eq!(pyramid.signs, pivot.signs, "{name}");
        assert!(pyramid.levels.iter().all(|&l| l == 2), "{name}");
        let (a, b) = (decoded(&pivot, None).0, decoded(&pyramid, None).0);
        assert_eq!(a.positions, b.positions, "{name}");
        assert_eq!(a.triangles, b.triangles, "{name}");
    }
}

#[test]
fn lifting_reproduces_every_token_plane_exactly() {
    use p2v_core::decode::cube::CORNER_OFFSETS;
    use p2v_core::decode::lift::lift;
    use p2v_core::geom::grid::{Grid, pack, unpack};
    let mesh = load("rocker-arm.obj");
    let t = tokens(&mesh, custom(&[32, 64, 128], &[0.6, 0.3, 0.1]), Score::Error);
    assert!(t.tokens_per_level().iter().all(|&n| n > 0), "{:?}", t.tokens_per_level());
    let grid = Grid::new(128).expect("grid");
    let lifted = lift(&t, grid).expect("lift");
    let h = grid.h();
    // Each token's voxel, by level and key.
    let mut by_voxel = std::collections::HashMap::new();
    for k in 0..t.len() {
        let r = t.meta.levels[usize::from(t.levels[k])];
        by_voxel.insert((r, pack(Grid::new(r).expect("level").cell_of(t.pivots[k]))), k);
    }
    for (i, &key) in lifted.keys.iter().enumerate() {
        let fine = unpack(key);
        let k = t
            .meta
            .levels
            .iter()
            .find_map(|&r| by_voxel.get(&(r, pack(fine / (128 / r)))).copied())
            .unwrap_or_else(|| panic!("cell {fine} has no token"));
        let level = Grid::new(t.meta.levels[usize::from(t.levels[k])]).expect("level");
        let p = t.pivots[k].as_dvec3();
        let n =
            f64::from(t.signs[k]) * (level.cell_center(level.cell_of(t.pivots[k])) - p).normalize();
        let corners = lifted.corner_values(i, h as f32);
        for (corner, o) in CORNER_OFFSETS.iter().enumerate() {
            let v = grid.vertex_pos(fine + p2v_core::glam::UVec3::from(o.map(u32::from)));
            let exact = (v - p).dot(n);
            assert!((f64::from(corners[corner]) - exact).abs() < LIFT_TOL, "{fine} {corner}");
        }
    }
}

#[test]
fn a_finer_ratio_costs_tokens_and_lowers_the_chamfer_distance() {
    use p2v_core::eval::metrics::{chamfer, sample_surface};
    for name in ["spot.obj", "fandisk.obj"] {
        let mesh = load(name);
        let unit = unit_frame(&mesh);
        let reference = sample_surface(&unit, 100_000, 3).expect("samples");
        let rows: Vec<(usize, f64)> = [[0.85, 0.10, 0.05], [0.5, 0.35, 0.15], [0.2, 0.3, 0.5]]
            .iter()
            .map(|ratios| {
                let t = tokens(&mesh, custom(&[32, 64, 128], ratios), Score::Error);
                let samples = sample_surface(&decoded(&t, None).0, 100_000, 4).expect("samples");
                (t.len(), chamfer(&reference, &samples).expect("chamfer").l1)
            })
            .collect();
        println!("{name}: (tokens, CD-L1) per ratio, coarse to fine: {rows:?}");
        for w in rows.windows(2) {
            assert!(w[1].0 > w[0].0 && w[1].1 < w[0].1, "{name}: {rows:?}");
        }
    }
}
