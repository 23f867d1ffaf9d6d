//! `p2v watertight`: any mesh → a closed surface around it (unsigned distance, flood fill of
//! the outside, marching cubes).

use std::path::PathBuf;

use anyhow::Context;
use p2v_core::io;
use p2v_core::repair::watertight::{Components, WatertightOptions, make_watertight};

use super::{check_mesh_output, load_mesh, report_mesh};
use crate::Global;
use crate::report::{Progress, Report};

/// Convert a mesh with holes, open parts or self-intersections into a watertight one: the outer
/// surface at a small offset around it, from a grid of resolution R.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  p2v watertight teapot.obj -o teapot.closed.glb\n  p2v watertight scan.ply -o scan.closed.ply --res 1024 --largest-only"
)]
pub struct Args {
    /// Input mesh.
    input: PathBuf,
    /// Output mesh: .obj, .ply or .glb.
    #[arg(short, long)]
    output: PathBuf,
    /// Grid resolution of the conversion (16..=2048).
    #[arg(long, value_name = "R", default_value_t = WatertightOptions::default().res)]
    res: u32,
    /// Distance of the surface from the input, in voxels (more than 0.5, at most 4).
    #[arg(long, value_name = "VOXELS", default_value_t = WatertightOptions::default().offset)]
    offset: f64,
    /// Keep only the largest component of the converted surface (the paper's rule; by
    /// default every outer part is kept).
    #[arg(long)]
    largest_only: bool,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    check_mesh_output(&args.output)?;
    let opts = WatertightOptions {
        res: args.res,
        offset: args.offset,
        components: if args.largest_only { Components::Largest } else { Components::All },
    };
    opts.validate()?;
    let progress = Progress::new(global, "watertight");
    let mut stages = progress.stages();
    let (mesh, clean) = load_mesh(&args.input, global, &mut stages)?;
    let out = stages
        .run("watertight", || make_watertight(&mesh, &opts, global.memory_limit()))
        .with_context(|| format!("cannot convert {}", args.input.display()))?;
    stages
        .run("write", || io::write_mesh(&out.mesh, &args.output))
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    progress.finish();

    let mut report = Report::default();
    report.set("input", args.input.display().to_string());
    report.set("output", args.output.display().to_string());
    report.set("options", opts);
    report_mesh(&mut report, "input_mesh", &mesh);
    report.set("clean", clean);
    report.set("conversion", out.stats);
    report_mesh(&mut report, "mesh", &out.mesh);
    report.timings("timings", &stages.times);
    report.print(global)?;
    Ok(())
}
