//! `p2v batch`: a folder or a list of meshes → one `.p2v` file each, several files at a time,
//! resumable, and split into shards for job schedulers. The work is [`p2v_core::batch`]'s; this
//! command parses the options, shows progress and writes the summary.
//!
//! - **Inputs** are sorted by their relative path (to the folder, or to the deepest folder that
//!   holds every listed file), so every machine sees the same list; `--shard K/N` takes the
//!   files at positions `K, K + N, K + 2N, …` of it.
//! - **Outputs** mirror the relative paths under the output folder with the extension replaced
//!   by `.p2v` (`chairs/a.obj` → `chairs/a.p2v`); where two inputs of one folder differ only by
//!   extension, both keep it (`a.obj.p2v`, `a.ply.p2v`).
//! - **Resuming**: an output that reads as a valid token file made from the same input bytes
//!   (SHA-256) with the same options is kept and not redone. Every output is written to a
//!   temporary file and renamed, and the temporary files a killed run left behind for this
//!   shard's outputs are removed, so no partial file survives a `kill -9`.
//! - **`--check`** decodes each new token file and fails the input when the decode is not
//!   watertight, so that a dataset holds only tokens that decode closed.
//! - **Failures** never stop the other files (a panic included); each is one JSON line of
//!   `failures.jsonl` (`failures-K-of-N.jsonl` for a shard), rewritten at the end of every run,
//!   and the exit code is non-zero when any file failed.
//! - **Determinism**: each output depends only on its input and the options, not on `--jobs`,
//!   `--threads` or the order files finish in.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::Context;
use p2v_core::batch::{self, BatchOptions, Outcome, Shard};
use p2v_core::{Error, io};

use super::{EncodeArgs, create_output_folder};
use crate::Global;
use crate::report::{Progress, Report};

/// Encode every mesh of a folder or list into .p2v token files, several at a time; resumable,
/// and shardable across machines.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  p2v batch meshes/ -o tokens/ --preset pivot-256 --jobs 2\n  p2v batch list.txt -o tokens/ --watertight --shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT"
)]
pub struct Args {
    /// A folder of meshes (searched recursively for .obj, .gltf, .glb, .stl, .ply; hidden
    /// entries skipped) or a text file listing mesh paths, one a line, relative to the list's
    /// folder (blank lines and lines starting with # are skipped).
    input: PathBuf,
    /// Output folder: one .p2v per input at the input's relative path, and failures.jsonl.
    #[arg(short, long)]
    output: PathBuf,
    #[command(flatten)]
    encode: EncodeArgs,
    /// Files encoded at the same time; they share the --threads pool and the memory.
    #[arg(long, value_name = "N", default_value_t = 2)]
    jobs: usize,
    /// Encode only shard K of N (K counts from 0): the files at positions K, K+N, K+2N, … of
    /// the sorted list.
    #[arg(long, value_name = "K/N")]
    shard: Option<Shard>,
    /// Decode every new token file and fail the input (writing nothing) when the decode is not
    /// watertight.
    #[arg(long)]
    check: bool,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    anyhow::ensure!((1..=256).contains(&args.jobs), "--jobs must be 1..=256, got {}", args.jobs);
    let encode = args.encode.options()?;
    let all = batch::plan(&args.input, &args.output)
        .with_context(|| format!("cannot list the inputs of {}", args.input.display()))?;
    let listed = all.len();
    let items = match args.shard {
        Some(shard) => shard.select(all),
        None => all,
    };
    create_output_folder(&args.output)?;

    // Each job may use its share of the limit (of the memory available when the batch starts).
    let memory_limit = global.memory_limit().share(args.jobs);
    let opts = BatchOptions {
        encode: p2v_core::EncodeOptions { memory_limit, ..encode },
        sign_given: args.encode.sign_given(),
        check: args.check,
        jobs: args.jobs,
        clean: global.clean_options(),
    };
    let start = Instant::now();
    let progress = Progress::counter(global, "batch", items.len());
    let failed = AtomicUsize::new(0);
    let outcomes = batch::run(&items, &opts, |i, outcome| {
        if let Outcome::Encoded { warnings, .. } = outcome {
            for warning in warnings {
                progress.warn(&format!("{}: {warning}", items[i].input.display()));
            }
        }
        if matches!(outcome, Outcome::Failed { .. }) {
            failed.fetch_add(1, Ordering::Relaxed);
        }
        let f = failed.load(Ordering::Relaxed);
        progress.advance(if f > 0 { format!("{f} failed") } else { String::new() });
    });
    progress.finish();
    let seconds = start.elapsed().as_secs_f64();

    let failures_path = args.output.join(Shard::failures_file(args.shard));
    let (mut encoded, mut up_to_date, mut tokens, mut winding) = (0, 0, 0, 0);
    for outcome in &outcomes {
        match outcome {
            Outcome::Encoded { tokens: n, winding_chosen, .. } => {
                encoded += 1;
                tokens += n;
                winding += usize::from(*winding_chosen);
            }
            Outcome::UpToDate => up_to_date += 1,
            Outcome::Failed { .. } => {}
        }
    }
    let failed = items.len() - encoded - up_to_date;
    let failures = batch::failures_jsonl(&items, &outcomes);
    io::write_atomic(&failures_path, |w| {
        w.write_all(failures.as_bytes()).map_err(|e| Error::io(&failures_path, e))
    })
    .with_context(|| format!("cannot write {}", failures_path.display()))?;

    let mut report = Report::default();
    report.set("input", args.input.display().to_string());
    report.set("output", args.output.display().to_string());
    report.set("preset", opts.encode.preset.name());
    report.set("watertight", opts.encode.watertight);
    report.set("listed", listed);
    if let Some(s) = args.shard {
        report.set("shard", s.to_string());
    }
    report.set("files", items.len());
    report.set("encoded", encoded);
    report.set("up_to_date", up_to_date);
    report.set("failed", failed);
    report.set("winding_signs_chosen", winding);
    report.set("tokens", tokens);
    report.set("jobs", args.jobs);
    report.set("seconds", seconds);
    report.set("files_per_minute", (encoded + failed) as f64 / (seconds / 60.0).max(1e-9));
    report.set("failures", failures_path.display().to_string());
    report.print(global)?;
    anyhow::ensure!(
        failed == 0,
        "{failed} of {} files failed: see {}",
        items.len(),
        failures_path.display()
    );
    Ok(())
}
