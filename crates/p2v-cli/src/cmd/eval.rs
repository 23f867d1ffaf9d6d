//! `p2v eval`: the metrics between two meshes, in the first one's normalized frame.

use std::path::PathBuf;

use anyhow::Context;
use p2v_eval::evaluate_meshes;

use super::{MetricArgs, load_mesh, report_mesh};
use crate::Global;
use crate::report::{Progress, Report};

/// Compare a mesh with a reference: Chamfer, EMD, F-scores and exact point-to-surface
/// distances, with the reference's sampling floor beside them.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Distances are in REF's normalized frame (its bounding box fitted into the unit cube, \
                  both meshes mapped alike) and shown x10^3.\n\nExample:\n  p2v eval bunny.obj bunny.decoded.obj --json"
)]
pub struct Args {
    /// The reference mesh.
    reference: PathBuf,
    /// The mesh to score against it (e.g. a decoded mesh in the input's frame).
    candidate: PathBuf,
    #[command(flatten)]
    metrics: MetricArgs,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    let opts = args.metrics.options()?;
    let progress = Progress::new(global, "eval");
    let mut stages = progress.stages();
    let (reference, _) = load_mesh(&args.reference, global, &mut stages)?;
    let (candidate, _) = load_mesh(&args.candidate, global, &mut stages)?;
    let eval = stages
        .run("metrics + floor", || evaluate_meshes(&reference, &candidate, &opts))
        .context("cannot compare the meshes")?;
    progress.finish();

    let mut report = Report::default();
    report.set("reference", args.reference.display().to_string());
    report.set("candidate", args.candidate.display().to_string());
    report.set("frame", "reference normalized, distances x1e3");
    report.set("normalization", eval.normalization);
    report.set("metrics", &eval.scores);
    report.set("floor", &eval.floor);
    report_mesh(&mut report, "reference_mesh", &reference);
    report_mesh(&mut report, "candidate_mesh", &candidate);
    report.timings("timings", &stages.times);
    report.print(global)?;
    Ok(())
}
