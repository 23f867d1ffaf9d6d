//! `p2v report`: every preset on every mesh of a folder, as tables, CSV, JSON and SVG plots.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use p2v_eval::{EvalPreset, Event, ReportOptions, evaluate_files, list_files, write_report};

use super::{MetricArgs, create_output_folder};
use crate::Global;
use crate::report::Report;

/// Encode, decode and score every mesh of a folder with each preset; skip (and list) files
/// that do not load or are not watertight.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Writes results.csv, artifacts.csv, results.json, summary.md, tradeoff.svg and artifacts.svg.\n\n\
                  Example:\n  p2v report tests/data/meshes --presets pivot-128,pivot-256,grid-sdf-256 -o report/"
)]
pub struct Args {
    /// Folder of meshes (its files, not its subfolders).
    dir: PathBuf,
    /// Presets, comma-separated: pivot-R (tokens) and grid-sdf-R (exact SDF on the same cells).
    #[arg(long, value_delimiter = ',', default_value = "pivot-128,pivot-256,grid-sdf-256")]
    presets: Vec<String>,
    /// Output folder (created if missing).
    #[arg(short, long)]
    output: PathBuf,
    /// Resolutions of the ambiguity diagnostics, comma-separated (the artifact plot).
    #[arg(long, value_delimiter = ',', default_values_t = [64u32, 128, 256, 512])]
    analyze_res: Vec<u32>,
    /// One mesh at a time with every thread: slower, but timings free of the other meshes' load.
    #[arg(long)]
    one_mesh_at_a_time: bool,
    #[command(flatten)]
    metrics: MetricArgs,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    let presets =
        args.presets.iter().map(|p| p.parse::<EvalPreset>()).collect::<Result<Vec<_>, _>>()?;
    let opts = ReportOptions {
        presets,
        metrics: args.metrics.options()?,
        analyze_res: args.analyze_res.clone(),
        parallel_meshes: !args.one_mesh_at_a_time,
        ..ReportOptions::default()
    };
    opts.validate()?;
    create_output_folder(&args.output)?;
    let files =
        list_files(&args.dir).with_context(|| format!("cannot list {}", args.dir.display()))?;
    let steps = opts.steps_per_mesh();
    let bar = if global.quiet || global.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(files.len() as u64 * steps)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} [{elapsed}<{eta}] {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.enable_steady_tick(Duration::from_millis(200));
    let observer = |e: Event<'_>| match e {
        Event::Done { mesh, step } => {
            bar.inc(1);
            bar.set_message(format!("{mesh}: {step}"));
        }
        Event::Skipped { file } => {
            bar.inc(steps);
            bar.set_message(format!("{file}: skipped"));
        }
    };
    let report = evaluate_files(&args.dir, &files, &opts, &observer)
        .with_context(|| format!("cannot evaluate {}", args.dir.display()))?;
    bar.finish_and_clear();
    let written = write_report(&report, &args.output)
        .with_context(|| format!("cannot write the report into {}", args.output.display()))?;

    let mut out = Report::default();
    out.set("dir", args.dir.display().to_string());
    out.set("evaluated", report.meshes.iter().map(|m| m.file.clone()).collect::<Vec<_>>());
    out.set(
        "skipped",
        report.skipped.iter().map(|s| format!("{}: {}", s.file, s.reason)).collect::<Vec<_>>(),
    );
    out.set(
        "failures",
        report
            .failures
            .iter()
            .map(|f| format!("{} {}: {}", f.mesh, f.preset, f.reason))
            .collect::<Vec<_>>(),
    );
    for s in &report.summary {
        out.set(
            &s.preset,
            serde_json::json!({
                "meshes": s.meshes,
                "tokens_mean": s.tokens,
                "cd_l1_e3": s.cd_l1_e3,
                "f_score": s.fscores.first(),
                "p2s_mean_e3": s.p2s_mean_e3,
                "floor_cd_l1_e3": s.floor_cd_l1_e3,
                "boundary_edges": s.boundary_edges,
                "encode_s_mean": s.encode_seconds,
                "decode_s_mean": s.decode_seconds,
            }),
        );
    }
    out.set("files", written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>());
    out.set("wall_seconds", report.wall_seconds);
    out.print(global)?;
    Ok(())
}
