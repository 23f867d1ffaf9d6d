//! `p2v encode`: a mesh file → a `.p2v` token file.

use std::path::PathBuf;

use anyhow::Context;
use p2v_core::pipeline::encode;
use p2v_core::token::SourceInfo;

use super::{EncodeArgs, load_mesh};
use crate::Global;
use crate::report::{Progress, Report};

/// Encode a mesh (OBJ, glTF/GLB, STL, PLY) into pivot-voxel tokens.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  p2v encode bunny.obj -o bunny.p2v --preset pivot-256\n  p2v encode scan.ply -o scan.p2v --watertight --watertight-res 512"
)]
pub struct Args {
    /// Input mesh.
    input: PathBuf,
    /// Output token file (.p2v, a safetensors container).
    #[arg(short, long)]
    output: PathBuf,
    #[command(flatten)]
    encode: EncodeArgs,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    let mut opts = args.encode.options()?;
    opts.memory_limit = global.memory_limit();
    let progress = Progress::new(global, "encode");
    let mut stages = progress.stages();
    let (mesh, clean) = load_mesh(&args.input, &mut stages)?;
    if let Some(note) = args.encode.choose_sign(&mesh, &mut opts) {
        progress.note(global, &format!("{}: {note}", args.input.display()));
    }
    let source = SourceInfo::of_file(&args.input)?;
    let encoded = encode(&mesh, &opts, Some(source), &mut stages)
        .with_context(|| format!("cannot encode {}", args.input.display()))?;
    stages
        .run("write", || encoded.tokens.write(&args.output))
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    progress.finish();

    let mut report = Report::default();
    report.set("input", args.input.display().to_string());
    report.set("output", args.output.display().to_string());
    report.set("preset", &encoded.tokens.meta.preset);
    report.set("triangles", mesh.triangles.len());
    report.set("clean", clean);
    report.set("sign", encoded.tokens.meta.pivot.sign);
    report.set("watertight", encoded.tokens.meta.watertight);
    report.set("tokens", encoded.tokens.len());
    report.set("pivots_moved", encoded.pivot_stats);
    report.timings("timings", &stages.times);
    report.print(global);
    Ok(())
}
