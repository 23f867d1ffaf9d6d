//! `p2v decode`: a `.p2v` token file → a watertight mesh file.

use std::path::PathBuf;

use anyhow::Context;
use p2v_core::pipeline::DecodeOptions;
use p2v_core::{TokenSet, io};

use super::{DecodeArgs, check_decodable, check_mesh_output, open_decoder, report_mesh};
use crate::Global;
use crate::report::{Progress, Report};

/// Decode pivot-voxel tokens into a watertight mesh (OBJ, binary PLY or GLB by extension).
#[derive(Debug, clap::Args)]
#[command(after_help = "Example:\n  p2v decode bunny.p2v -o bunny.glb")]
pub struct Args {
    /// Input token file (.p2v).
    input: PathBuf,
    /// Output mesh: .obj, .ply or .glb.
    #[arg(short, long)]
    output: PathBuf,
    #[command(flatten)]
    decode: DecodeArgs,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    check_mesh_output(&args.output)?;
    let opts = DecodeOptions { memory_limit: global.memory_limit(), ..args.decode.options() };
    let progress = Progress::new(global, "decode");
    let mut stages = progress.stages();
    let tokens = stages.run("read", || TokenSet::read(&args.input))?;
    check_decodable(&tokens, &opts)
        .with_context(|| format!("cannot decode {}", args.input.display()))?;
    let decoder = open_decoder(&args.decode, global, &mut stages)?;
    let decoded = decoder
        .decode(&tokens, &opts, &mut stages)
        .with_context(|| format!("cannot decode {}", args.input.display()))?;
    stages
        .run("write", || io::write_mesh(&decoded.mesh, &args.output))
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    progress.finish();

    let mut report = Report::default();
    report.set("input", args.input.display().to_string());
    report.set("output", args.output.display().to_string());
    report.set("tokens", tokens.len());
    report.set("decode_res", decoded.res);
    report.set("device", decoder.device());
    report.set("field", decoded.field);
    report_mesh(&mut report, "mesh", &decoded.mesh);
    report.timings("timings", &stages.times);
    report.print(global);
    Ok(())
}
