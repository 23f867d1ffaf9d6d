//! `p2v roundtrip`: encode and decode in memory, and report what came back.

use std::path::PathBuf;

use anyhow::Context;
use p2v_core::eval::metrics::{P2s, p2s_to_mesh, sample_surface};
use p2v_core::format::SourceInfo;
use p2v_core::geom::closest::MeshBvh;
use p2v_core::io::{self, MeshFormat};
use p2v_core::{DecodeOptions, encode::encode_with};
use p2v_core::{TokenSet, TriMesh};

use super::{
    DecodeArgs, EncodeArgs, check_decodable, check_mesh_output, load_mesh, mesh_summary,
    open_decoder, report_mesh,
};
use crate::Global;
use crate::report::{Progress, Report};

/// The mesh bundled in the binary: Spot, by Keenan Crane (CC0), 5,856 triangles.
const BUNDLED: &[u8] = include_bytes!("../../assets/spot.obj");
const BUNDLED_NAME: &str = "spot.obj (bundled)";

/// Encode a mesh and decode it again in memory; report tokens, topology and timings.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  p2v roundtrip\n  p2v roundtrip fandisk.obj -o fandisk.decoded.glb --preset pivot-256"
)]
pub struct Args {
    /// Input mesh (default: a mesh bundled in the binary).
    input: Option<PathBuf>,
    /// Write the decoded mesh here (.obj, .ply or .glb).
    #[arg(short, long)]
    output: Option<PathBuf>,
    #[command(flatten)]
    encode: EncodeArgs,
    #[command(flatten)]
    decode: DecodeArgs,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    if let Some(out) = &args.output {
        check_mesh_output(out)?;
    }
    let mut opts = args.encode.options()?;
    opts.memory_limit = global.memory_limit();
    let dopts = DecodeOptions { memory_limit: global.memory_limit(), ..args.decode.options() };
    let progress = Progress::new(global, "roundtrip");
    let mut stages = progress.stages();
    let (mesh, clean, source) = match &args.input {
        Some(path) => {
            let (mesh, clean) = load_mesh(path, global, &mut stages)?;
            (mesh, clean, SourceInfo::of_file(path)?)
        }
        None => {
            let raw = stages.run("read", || io::read_mesh_bytes(BUNDLED, MeshFormat::Obj))?;
            let (mesh, clean) = stages.run("clean", || raw.clean_with(&global.clean_options()))?;
            (mesh, clean, SourceInfo::of_bytes(BUNDLED_NAME, BUNDLED))
        }
    };
    let name = source.name.clone();
    if let Some(note) = args.encode.choose_sign(&clean, &mut opts) {
        progress.note(global, &format!("{name}: {note}"));
    }
    let encoded = encode_with(&mesh, &opts, Some(source), &mut stages)
        .with_context(|| format!("cannot encode {name}"))?;
    let encode_times = std::mem::take(&mut stages.times);
    check_decodable(&encoded.tokens, &dopts).context("cannot decode the tokens")?;
    let decoder = open_decoder(&args.decode, global, &mut stages)?;
    let decoded =
        decoder.decode(&encoded.tokens, &dopts, &mut stages).context("cannot decode the tokens")?;
    if let Some(out) = &args.output {
        stages
            .run("write", || io::write_mesh(&decoded.mesh, out))
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    let mut checks = progress.stages();
    let quality = checks
        .run("p2s", || point_to_surface(&mesh, &decoded.mesh, &encoded.tokens, dopts.normalized))?;
    let decoded_mesh = checks.run("topology", || mesh_summary(&decoded.mesh));
    progress.finish();

    let mut report = Report::default();
    report.set("input", name);
    report.set("preset", &encoded.tokens.meta.preset);
    report_mesh(&mut report, "input_mesh", &mesh);
    report.set("clean", clean);
    report.set("tokens", encoded.tokens.len());
    report.set("token_bytes", encoded.tokens.to_bytes()?.len());
    report.set("pivots_moved", encoded.pivot_stats);
    report.set("device", decoder.device());
    report.set("field", decoded.field);
    report.set("decoded_mesh", decoded_mesh);
    report.set("p2s_x1e3", quality);
    if let Some(out) = &args.output {
        report.set("output", out.display().to_string());
    }
    report.timings("encode_timings", &encode_times);
    report.timings("decode_timings", &stages.times);
    report.timings("check_timings", &checks.times);
    report.print(global)?;
    Ok(())
}

/// Exact point-to-surface distances between the input and the decoded mesh in the normalized
/// frame, ×10³ (SPEC §6), both directions, 20k samples per side.
fn point_to_surface(
    input: &TriMesh,
    decoded: &TriMesh,
    tokens: &TokenSet,
    decoded_is_normalized: bool,
) -> anyhow::Result<serde_json::Value> {
    const SAMPLES: usize = 20_000;
    let norm = tokens.meta.normalization;
    let unit_in = norm.apply(input);
    let unit_out = if decoded_is_normalized { decoded.clone() } else { norm.apply(decoded) };
    let one_way = |from: &TriMesh, to: &TriMesh| -> anyhow::Result<P2s> {
        let samples = sample_surface(from, SAMPLES, 1)?;
        Ok(p2s_to_mesh(&samples, &MeshBvh::build(to))?)
    };
    let (a, b) = (one_way(&unit_in, &unit_out)?, one_way(&unit_out, &unit_in)?);
    Ok(serde_json::json!({
        "input_to_decoded_mean": a.mean * 1e3,
        "input_to_decoded_max": a.max * 1e3,
        "decoded_to_input_mean": b.mean * 1e3,
        "decoded_to_input_max": b.max * 1e3,
    }))
}
