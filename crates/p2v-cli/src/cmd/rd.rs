//! `p2v rd`: rate–distortion curves of uniform tokens and pyramids, decoded at one resolution.

use std::path::PathBuf;

use anyhow::Context;
use p2v_core::encode::rd::Budget;
use p2v_eval::{RdOptions, rd_curves, write_rd};

use super::{MetricArgs, create_output_folder, load_mesh};
use crate::Global;
use crate::report::{Progress, Report};

/// Tokens against exact point-to-surface error per mesh: pivot-R at each uniform resolution and
/// the pyramid at each budget (and fixed shares), all decoded at --decode-res, with the area
/// between the uniform curve and the pyramid's.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Writes rd.csv, rd_gaps.csv and rd.svg.\n\nExample:\n  p2v rd tests/data/meshes/spot.obj tests/data/meshes/fandisk.obj -o rd/ --budgets 0.1,0.15,0.2,0.3"
)]
pub struct Args {
    /// Meshes.
    #[arg(required = true)]
    meshes: Vec<PathBuf>,
    /// Output folder (created if missing).
    #[arg(short, long)]
    output: PathBuf,
    /// Resolutions of the uniform curve.
    #[arg(long, value_delimiter = ',', default_values_t = [128u32, 256, 512])]
    uniform: Vec<u32>,
    /// Pyramid levels, ascending; the finest is the decode resolution.
    #[arg(long, value_delimiter = ',', default_values_t = [128u32, 256, 512])]
    levels: Vec<u32>,
    /// Budgets of the budgeted pyramid: token counts or shares of the finest level's tokens.
    #[arg(long, value_delimiter = ',', default_value = "0.1,0.15,0.2,0.3")]
    budgets: Vec<String>,
    /// Fixed shares of the pyramid by score, one point each, sets separated by ';' and shares
    /// by '/', e.g. "0.85/0.1/0.05;0.6/0.25/0.15"; "none" for no such point.
    #[arg(long, default_value = "0.85/0.1/0.05")]
    shares: String,
    /// The common decode resolution.
    #[arg(long, default_value_t = 512)]
    decode_res: u32,
    #[command(flatten)]
    metrics: MetricArgs,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    let budgets = args.budgets.iter().map(|b| b.parse::<Budget>()).collect::<Result<_, _>>()?;
    let shares = if args.shares == "none" {
        Vec::new()
    } else {
        args.shares
            .split(';')
            .map(|set| {
                set.split('/')
                    .map(|x| x.trim().parse::<f64>())
                    .collect::<Result<Vec<_>, _>>()
                    .with_context(|| {
                        format!("--shares: {set:?} is not shares such as 0.85/0.1/0.05")
                    })
            })
            .collect::<anyhow::Result<_>>()?
    };
    let opts = RdOptions {
        uniform: args.uniform.clone(),
        levels: args.levels.clone(),
        budgets,
        shares,
        decode_res: args.decode_res,
        metrics: args.metrics.options()?,
    };
    opts.validate()?;
    create_output_folder(&args.output)?;
    let progress = Progress::counter(global, "rd", args.meshes.len());
    let mut curves = Vec::new();
    for path in &args.meshes {
        let (mesh, _) = load_mesh(path, global, &mut p2v_core::Stages::default())?;
        let name = path
            .file_name()
            .map_or_else(|| path.display().to_string(), |n| n.to_string_lossy().into_owned());
        curves.push(
            rd_curves(&name, &mesh, &opts).with_context(|| format!("cannot measure {name}"))?,
        );
        progress.advance(name);
    }
    progress.finish();
    let written = write_rd(&curves, &args.output)
        .with_context(|| format!("cannot write into {}", args.output.display()))?;
    let mut report = Report::default();
    report.set("decode_res", args.decode_res);
    report.set("curves", &curves);
    report.set("files", written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>());
    report.print(global)?;
    Ok(())
}
