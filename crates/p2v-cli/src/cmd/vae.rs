//! `p2v vae encode|decode|roundtrip`: tokens ↔ Pyramid VAE latents through an exported model
//! (`p2v-vae`), and the whole chain mesh → tokens → latents → tokens → mesh with its metrics.

use std::path::PathBuf;

use anyhow::Context;
use p2v_core::TokenSet;
use p2v_core::decode::field::FieldOptions;
use p2v_core::eval::metrics::{Comparison, MetricOptions, compare_meshes};
use p2v_core::format::SourceInfo;
use p2v_core::{DecodeOptions, Decoded, decode::decode_with, encode::encode_with};
use p2v_vae::codec::{DEFAULT_BATCH, StageRun, decode_latents, encode_tokens};
use p2v_vae::latents::Latents;
use p2v_vae::model::VaeModel;
use serde_json::json;

use super::{DecodeArgs, EncodeArgs, check_mesh_output, check_output, load_mesh, report_mesh};
use crate::Global;
use crate::report::{Progress, Report};

/// Pyramid VAE: compress tokens into per-block latents and back (ONNX Runtime).
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    Encode(EncodeCmd),
    Decode(DecodeCmd),
    Roundtrip(Box<RoundtripCmd>),
}

/// Which model and how to batch.
#[derive(Debug, clap::Args)]
struct ModelArgs {
    /// Model folder (model.json + ONNX files); default $P2V_VAE_MODEL, else the shipped
    /// models/vae-small.
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// Blocks per ONNX Runtime call.
    #[arg(long, default_value_t = DEFAULT_BATCH, value_name = "N")]
    batch: usize,
}

impl ModelArgs {
    fn dir(&self) -> PathBuf {
        self.model
            .clone()
            .or_else(|| std::env::var_os("P2V_VAE_MODEL").map(PathBuf::from))
            .unwrap_or_else(|| PathBuf::from(p2v_vae::SHIPPED_MODEL_DIR))
    }

    fn open(&self) -> anyhow::Result<(VaeModel, String)> {
        anyhow::ensure!(self.batch >= 1, "--batch must be at least 1");
        let dir = self.dir();
        let model = VaeModel::open(&dir, rayon::current_num_threads())
            .with_context(|| format!("cannot open the VAE model {}", dir.display()))?;
        let name = dir
            .canonicalize()
            .unwrap_or(dir)
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        Ok((model, name))
    }
}

/// Encode a token file into per-block latents.
#[derive(Debug, clap::Args)]
#[command(after_help = "Example:\n  p2v vae encode bunny.p2v -o bunny.latents.safetensors")]
struct EncodeCmd {
    /// Input token file (.p2v).
    input: PathBuf,
    /// Output latent file (.safetensors).
    #[arg(short, long)]
    output: PathBuf,
    /// Macro-blocks per axis (default: r_max / 32, or for one-level tokens and a model without
    /// that stage, blocks of the model's largest stage).
    #[arg(long, value_name = "B")]
    blocks_per_axis: Option<u32>,
    #[command(flatten)]
    model: ModelArgs,
}

/// Decode per-block latents into a token file.
#[derive(Debug, clap::Args)]
#[command(after_help = "Example:\n  p2v vae decode bunny.latents.safetensors -o bunny.vae.p2v")]
struct DecodeCmd {
    /// Input latent file (.safetensors).
    input: PathBuf,
    /// Output token file (.p2v).
    #[arg(short, long)]
    output: PathBuf,
    #[command(flatten)]
    model: ModelArgs,
}

/// Mesh → tokens → latents → tokens → mesh, with the metrics of the direct and the VAE decode
/// and the bytes of the mesh, the tokens and the latents.
///
/// The preset defaults to pyramid-512, the paper's input of the Pyramid VAE, which the shipped
/// model (models/vae-small) covers with its stages 8, 16 and 32. Every decode is closed; the
/// VAE's is made with --close-holes (holes of 1–2 voxels in its shell of tokens would join the
/// inside to the outside).
#[derive(Debug, clap::Args)]
#[command(after_help = "Example:\n  p2v vae roundtrip spot.obj -o spot.vae.obj --preset pivot-128")]
#[command(mut_arg("preset", |a| a.default_value("pyramid-512")))]
struct RoundtripCmd {
    /// Input mesh.
    input: PathBuf,
    /// Write the mesh decoded through the VAE here (.obj, .ply or .glb).
    #[arg(short, long)]
    output: Option<PathBuf>,
    /// Surface samples per mesh for the metrics (at most 10,000,000).
    #[arg(long, default_value_t = MetricOptions::default().samples, value_name = "N")]
    samples: usize,
    /// Macro-blocks per axis (default as for `p2v vae encode`).
    #[arg(long, value_name = "B")]
    blocks_per_axis: Option<u32>,
    #[command(flatten)]
    encode: EncodeArgs,
    #[command(flatten)]
    decode: DecodeArgs,
    #[command(flatten)]
    model: ModelArgs,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    match args.command {
        Command::Encode(a) => run_encode(a, global),
        Command::Decode(a) => run_decode(a, global),
        Command::Roundtrip(a) => run_roundtrip(*a, global),
    }
}

fn stage_report(runs: &[StageRun]) -> serde_json::Value {
    serde_json::to_value(runs).unwrap_or_default()
}

fn run_encode(a: EncodeCmd, global: &Global) -> anyhow::Result<()> {
    check_output(&a.output)?;
    let progress = Progress::new(global, "vae encode");
    let mut stages = progress.stages();
    let tokens = stages
        .run("read", || TokenSet::read(&a.input))
        .with_context(|| format!("cannot read {}", a.input.display()))?;
    let (mut model, name) = stages.run("load model", || a.model.open())?;
    let (latents, runs) = stages
        .run("vae encode", || {
            encode_tokens(&mut model, &name, &tokens, a.blocks_per_axis, a.model.batch)
        })
        .with_context(|| format!("cannot encode {}", a.input.display()))?;
    stages
        .run("write", || latents.write(&a.output))
        .with_context(|| format!("cannot write {}", a.output.display()))?;
    progress.finish();
    let mut report = Report::default();
    report.set("input", a.input.display().to_string());
    report.set("output", a.output.display().to_string());
    report.set("model", name);
    report.set("tokens", tokens.len());
    report.set("blocks", latents.len());
    report.set("latent_floats", latents.mean.len());
    report.set("stages", stage_report(&runs));
    report.timings("timings", &stages.times);
    report.print(global)?;
    Ok(())
}

fn run_decode(a: DecodeCmd, global: &Global) -> anyhow::Result<()> {
    check_output(&a.output)?;
    let progress = Progress::new(global, "vae decode");
    let mut stages = progress.stages();
    let latents = stages
        .run("read", || Latents::read(&a.input))
        .with_context(|| format!("cannot read {}", a.input.display()))?;
    let (mut model, name) = stages.run("load model", || a.model.open())?;
    let (tokens, runs) = stages
        .run("vae decode", || decode_latents(&mut model, &latents, a.model.batch))
        .with_context(|| format!("cannot decode {}", a.input.display()))?;
    stages
        .run("write", || tokens.write(&a.output))
        .with_context(|| format!("cannot write {}", a.output.display()))?;
    progress.finish();
    let mut report = Report::default();
    report.set("input", a.input.display().to_string());
    report.set("output", a.output.display().to_string());
    report.set("model", name);
    report.set("blocks", latents.len());
    report.set("tokens", tokens.len());
    report.set("stages", stage_report(&runs));
    report.timings("timings", &stages.times);
    report.print(global)?;
    Ok(())
}

/// The metrics that the report shows of one decode against the input (normalized frame).
fn metrics_json(c: &Comparison) -> serde_json::Value {
    let mut f = serde_json::Map::new();
    for s in &c.fscores {
        f.insert(format!("{}", s.tau), json!(s.f));
    }
    json!({
        "fscore": f,
        "cd_l1_x1e3": c.chamfer.l1 * 1e3,
        "cd_l2_x1e3": c.chamfer.l2 * 1e3,
        "emd_x1e3": c.emd * 1e3,
        "p2s_mean_x1e3": c.p2s_ref_to_cand.zip(c.p2s_cand_to_ref).map(|(a, b)| 0.5 * (a.mean + b.mean) * 1e3),
    })
}

fn decode_normalized(
    tokens: &TokenSet,
    dopts: &DecodeOptions,
    stages: &mut p2v_core::Stages<'_>,
    what: &str,
) -> anyhow::Result<Decoded> {
    let opts = DecodeOptions { normalized: true, ..*dopts };
    decode_with(tokens, &opts, stages).with_context(|| format!("cannot decode the {what} tokens"))
}

fn run_roundtrip(a: RoundtripCmd, global: &Global) -> anyhow::Result<()> {
    if let Some(out) = &a.output {
        check_mesh_output(out)?;
    }
    let opts = a.encode.options()?;
    let dopts = a.decode.options();
    let metric_opts = MetricOptions { samples: a.samples, ..MetricOptions::default() };
    metric_opts.validate()?;
    let progress = Progress::new(global, "vae roundtrip");
    let mut stages = progress.stages();
    let (mut model, name) = stages.run("load model", || a.model.open())?;
    let (mesh, _) = load_mesh(&a.input, global, &mut stages)?;
    let source = SourceInfo::of_file(&a.input)?;
    let encoded = encode_with(&mesh, &opts, Some(source), &mut stages)
        .with_context(|| format!("cannot encode {}", a.input.display()))?;
    let tokens = &encoded.tokens;
    let (latents, enc_runs) = stages
        .run("vae encode", || {
            encode_tokens(&mut model, &name, tokens, a.blocks_per_axis, a.model.batch)
        })
        .context("cannot encode the tokens with the VAE")?;
    let (vae_tokens, dec_runs) = stages
        .run("vae decode", || decode_latents(&mut model, &latents, a.model.batch))
        .context("cannot decode the latents")?;
    // The model's shells can have holes: they are closed before labelling (`--close-holes`).
    let vae_opts =
        DecodeOptions { field: FieldOptions { close_holes: true, ..dopts.field }, ..dopts };
    let vae_decoded = decode_normalized(&vae_tokens, &vae_opts, &mut stages, "VAE")?;
    let direct_decoded = decode_normalized(tokens, &dopts, &mut stages, "direct")?;
    let (vae_mesh, direct_mesh) = (&vae_decoded.mesh, &direct_decoded.mesh);
    let unit = stages.run("normalize input", || tokens.meta.normalization.apply(&mesh));
    let (direct, vae) = stages.run("metrics", || {
        rayon::join(
            || compare_meshes(&unit, direct_mesh, &metric_opts),
            || compare_meshes(&unit, vae_mesh, &metric_opts),
        )
    });
    let (direct, vae) = (direct?, vae?);
    if let Some(out) = &a.output {
        let written = if dopts.normalized {
            vae_mesh.clone()
        } else {
            tokens.meta.normalization.unapply(vae_mesh)
        };
        stages
            .run("write", || p2v_core::io::write_mesh(&written, out))
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    let bytes = stages.run("sizes", || -> anyhow::Result<serde_json::Value> {
        let mesh_bytes = std::fs::metadata(&a.input)
            .with_context(|| format!("cannot read {}", a.input.display()))?
            .len();
        Ok(json!({
            "mesh_file": mesh_bytes,
            "tokens_file": tokens.to_bytes()?.len(),
            "latents_file": latents.to_bytes()?.len(),
            // What a generator consumes: the posterior means, f32.
            "latent_means": latents.mean.len() * size_of::<f32>(),
        }))
    })?;
    progress.finish();

    let mut report = Report::default();
    report.set("input", a.input.display().to_string());
    report.set("preset", &tokens.meta.preset);
    report.set("model", name);
    report.set("tokens", tokens.len());
    report.set("blocks", latents.len());
    report.set("latent_floats", latents.mean.len());
    report.set("vae_tokens", vae_tokens.len());
    report.set("bytes", bytes);
    report.set("metrics_direct", metrics_json(&direct));
    report.set("metrics_vae", metrics_json(&vae));
    report.set("field_direct", direct_decoded.field);
    report.set("field_vae", vae_decoded.field);
    report_mesh(&mut report, "direct_mesh", direct_mesh);
    report_mesh(&mut report, "vae_mesh", vae_mesh);
    report.set("vae_encode_stages", stage_report(&enc_runs));
    report.set("vae_decode_stages", stage_report(&dec_runs));
    if let Some(out) = &a.output {
        report.set("output", out.display().to_string());
    }
    report.timings("timings", &stages.times);
    report.print(global)?;
    Ok(())
}
