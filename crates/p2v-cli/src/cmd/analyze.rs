//! `p2v analyze`: the ambiguity diagnostics of a mesh per resolution (paper appendix A).

use std::path::PathBuf;

use anyhow::Context;
use p2v_core::Normalization;
use p2v_core::encode::sign::Pseudonormals;
use p2v_core::eval::diagnostics::{AmbiguityStats, DiagnosticOptions, ambiguity};
use p2v_core::geom::active::ActiveVoxels;
use p2v_core::geom::closest::MeshBvh;
use p2v_core::geom::grid::Grid;
use p2v_core::geom::normalize::DEFAULT_MARGIN;

use super::{load_mesh, report_mesh};
use crate::Global;
use crate::report::{Progress, Report};

/// Share of active voxels where one plane cannot describe the surface: TopoC (normals of
/// probed closest points disagree) and HighCurv (closest points off one plane).
#[derive(Debug, clap::Args)]
#[command(after_help = "Example:\n  p2v analyze fandisk.obj --res 64,128,256 --json")]
pub struct Args {
    /// Input mesh.
    input: PathBuf,
    /// Grid resolutions, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [64u32, 128, 256, 512, 1024])]
    res: Vec<u32>,
    /// Probes per axis and voxel (n³ probes).
    #[arg(long, value_name = "N", default_value_t = DiagnosticOptions::default().probes_per_axis)]
    probes: u32,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    let opts = DiagnosticOptions { probes_per_axis: args.probes, ..DiagnosticOptions::default() };
    opts.validate()?;
    let progress = Progress::new(global, "analyze");
    let mut stages = progress.stages();
    let (mesh, _) = load_mesh(&args.input, global, &mut stages)?;
    let unit = stages
        .run("normalize", || Normalization::fit(&mesh, DEFAULT_MARGIN).map(|n| n.apply(&mesh)))
        .with_context(|| format!("cannot normalize {}", args.input.display()))?;
    let (bvh, normals) = stages.run("bvh + normals", || {
        rayon::join(|| MeshBvh::build(&unit), || Pseudonormals::new(&unit))
    });
    let mut per_res = Vec::new();
    for &r in &args.res {
        let grid = Grid::new(r)?;
        let active = stages.run("active voxels", || ActiveVoxels::find(&unit, grid));
        let flags = stages
            .run("diagnostics", || ambiguity(&unit, &active, &bvh, &normals, &opts))
            .with_context(|| format!("cannot diagnose at resolution {r}"))?;
        let seconds: f64 = stages.times.iter().rev().take(2).map(|t| t.seconds).sum();
        per_res.push((AmbiguityStats::of(r, &flags), seconds));
    }
    progress.finish();

    let mut report = Report::default();
    report.set("input", args.input.display().to_string());
    report_mesh(&mut report, "mesh", &mesh);
    report.set("options", opts);
    for (s, seconds) in per_res {
        report.set(
            &format!("res_{}", s.res),
            serde_json::json!({
                "active_voxels": s.active_voxels,
                "topo_c": s.topo_c,
                "high_curv": s.high_curv,
                "any": s.any,
                "topo_c_pct": 100.0 * s.topo_c_share,
                "high_curv_pct": 100.0 * s.high_curv_share,
                "any_pct": 100.0 * s.any_share,
                "seconds": seconds,
            }),
        );
    }
    report.timings("timings", &stages.times);
    report.print(global)?;
    Ok(())
}
