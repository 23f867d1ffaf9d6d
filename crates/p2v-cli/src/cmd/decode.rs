//! `p2v decode`: a `.p2v` token file → a watertight mesh file.

use std::path::PathBuf;

use anyhow::Context;
use p2v_core::DecodeOptions;
use p2v_core::{TokenSet, io};

use super::{DecodeArgs, check_decodable, check_mesh_output, mesh_report, open_decoder};
use crate::Global;
use crate::report::{Progress, Report};

/// Decode pivot-voxel tokens into a watertight mesh (OBJ, binary PLY or GLB by extension).
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  p2v decode bunny.p2v -o bunny.glb\n  p2v decode bunny-256.p2v -o bunny.ply --res 512   # lift pivot-256 tokens to the 512 grid"
)]
pub struct Args {
    /// Input token file (.p2v).
    input: PathBuf,
    /// Output mesh: .obj, .ply or .glb.
    #[arg(short, long)]
    output: PathBuf,
    /// Decode grid resolution (the same as --decode-res): a multiple of every token level,
    /// finer than the tokens' own to lift them (default: the tokens' finest level).
    #[arg(long, value_name = "R", conflicts_with = "decode_res")]
    res: Option<u32>,
    /// Also check the mesh's topology and report it (watertight, boundary, non-manifold and
    /// misoriented edges, components, Euler characteristic). It is a pass over every edge,
    /// 0.07–0.14 s and about 75 MB at pivot-512 on 2 cores (a sixth of the decode), for what
    /// the default `--cracks label` guarantees by construction and the tests hold.
    #[arg(long)]
    topology: bool,
    #[command(flatten)]
    decode: DecodeArgs,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    check_mesh_output(&args.output)?;
    let mut opts = DecodeOptions { memory_limit: global.memory_limit(), ..args.decode.options() };
    if args.res.is_some() {
        opts.res = args.res;
    }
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
    let topology = args.topology.then(|| stages.run("topology", || decoded.mesh.topology()));
    let mesh = mesh_report(&decoded.mesh, topology.as_ref());
    progress.finish();

    let mut report = Report::default();
    report.set("input", args.input.display().to_string());
    report.set("output", args.output.display().to_string());
    report.set("tokens", tokens.len());
    report.set("decode_res", decoded.res);
    report.set("device", decoder.device());
    report.set("field", decoded.field);
    report.set("mesh", mesh);
    report.timings("timings", &stages.times);
    report.print(global)?;
    Ok(())
}
