//! `p2v encode`: a mesh file → a `.p2v` token file.

use std::path::PathBuf;

use anyhow::Context;
use p2v_core::encode::encode_with;
use p2v_core::encode::pyramid::level_map_mesh;
use p2v_core::format::SourceInfo;
use p2v_core::io;

use super::{EncodeArgs, check_output, load_mesh, same_file};
use crate::Global;
use crate::report::{Progress, Report};

/// Encode a mesh (OBJ, glTF/GLB, STL, PLY) into pivot-voxel tokens.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  p2v encode bunny.obj -o bunny.p2v --preset pivot-256\n  p2v encode bunny.obj -o bunny.p2v --preset pyramid-512 --map-out bunny.map.glb\n  p2v encode bunny.obj -o bunny.p2v --levels 128,256,512 --ratios 0.7,0.2,0.1 --score paper\n  p2v encode scan.ply -o scan.p2v --watertight --watertight-res 512"
)]
pub struct Args {
    /// Input mesh.
    input: PathBuf,
    /// Output token file (.p2v, a safetensors container).
    #[arg(short, long)]
    output: PathBuf,
    /// Pyramids: also write the input mesh as GLB with every face coloured by the level of its
    /// block (finest red, then blue, green, cyan; grey outside the blocks).
    #[arg(long, value_name = "GLB")]
    map_out: Option<PathBuf>,
    #[command(flatten)]
    encode: EncodeArgs,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    let mut opts = args.encode.options()?;
    if args.map_out.is_some() && opts.preset.levels().len() < 2 {
        anyhow::bail!("--map-out needs a pyramid preset (e.g. --preset pyramid-512)");
    }
    opts.memory_limit = global.memory_limit();
    for path in std::iter::once(&args.output).chain(&args.map_out) {
        check_output(path)?;
    }
    if let Some(map) = &args.map_out {
        anyhow::ensure!(
            matches!(io::MeshFormat::from_path(map), Ok(io::MeshFormat::Glb)),
            "cannot write {}: --map-out writes GLB, name it .glb",
            map.display()
        );
        // The map would replace the tokens just written.
        anyhow::ensure!(
            !same_file(map, &args.output),
            "cannot write {}: --map-out names the token output too",
            map.display()
        );
    }
    let progress = Progress::new(global, "encode");
    let mut stages = progress.stages();
    let (mesh, clean) = load_mesh(&args.input, global, &mut stages)?;
    if let Some(note) = args.encode.choose_sign(&clean, &mut opts) {
        progress.note(global, &format!("{}: {note}", args.input.display()));
    }
    let source = SourceInfo::of_file(&args.input)?;
    let encoded = encode_with(&mesh, &opts, Some(source), &mut stages)
        .with_context(|| format!("cannot encode {}", args.input.display()))?;
    stages
        .run("write", || encoded.tokens.write(&args.output))
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    if let (Some(path), Some(map)) = (&args.map_out, &encoded.tokens.block_map) {
        let unit = encoded.tokens.meta.normalization.apply(&mesh);
        stages
            .run("map", || {
                let (colored, colors) =
                    level_map_mesh(&mesh, &unit, map, encoded.tokens.meta.levels.len())?;
                io::write_colored_glb(&colored, &colors, path)
            })
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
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
    if let Some(map) = &encoded.tokens.block_map {
        report.set("levels", &encoded.tokens.meta.levels);
        report.set("tokens_per_level", encoded.tokens.tokens_per_level());
        report.set("blocks_per_level", map.blocks_per_level(encoded.tokens.meta.levels.len()));
    }
    report.set("pivots_moved", encoded.pivot_stats);
    report.timings("timings", &stages.times);
    report.print(global)?;
    Ok(())
}
