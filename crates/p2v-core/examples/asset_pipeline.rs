//! An asset pipeline that embeds `p2v-core`: a GLB in, its pivot-voxel tokens, their decode
//! out as a GLB, with the checks a pipeline wants before it ships a file.
//!
//! ```sh
//! cargo run --release -p p2v-core --example asset_pipeline -- IN.glb OUT.glb [PRESET]
//! cargo run --release -p p2v-core --example asset_pipeline -- tests/data/meshes/Duck.glb /tmp/duck.glb pivot-256
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use p2v_core::encode::policy::choose_sign;
use p2v_core::format::SourceInfo;
use p2v_core::{DecodeOptions, EncodeOptions, Stages, decode, encode, io};

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("asset_pipeline: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run() -> p2v_core::Result<()> {
    let mut args = std::env::args_os().skip(1);
    let (Some(input), Some(output)) = (args.next().map(PathBuf::from), args.next()) else {
        return Err(p2v_core::Error::options("usage: asset_pipeline IN.glb OUT.glb [PRESET]"));
    };
    let preset = args.next().map_or(Ok("pivot-256".parse()?), |p| p.to_string_lossy().parse())?;

    // Read and clean: welds vertices, drops degenerate and duplicate triangles.
    let (mesh, cleaned) = io::read_mesh(&input)?.clean()?;
    println!("{}: {} triangles ({cleaned:?})", input.display(), mesh.triangles.len());

    // Encode, with the sign mode the mesh needs (winding numbers for open meshes).
    let mut opts = EncodeOptions { preset, ..Default::default() };
    if let Some(choice) = choose_sign(&cleaned.topology, &mut opts) {
        println!("note: {choice}");
    }
    let mut stages = Stages::default();
    let source = SourceInfo::of_file(&input)?;
    let encoded = encode::encode_with(&mesh, &opts, Some(source), &mut stages)?;
    let tokens = &encoded.tokens;
    println!(
        "{} tokens at {}, {} bytes",
        tokens.len(),
        opts.preset.name(),
        tokens.to_bytes()?.len()
    );

    // Decode in the input's frame and check the result before writing it.
    let decoded = decode::decode_with(tokens, &DecodeOptions::default(), &mut stages)?;
    let topology = decoded.mesh.topology();
    println!(
        "decoded: {} triangles, watertight {}, {} components",
        decoded.mesh.triangles.len(),
        topology.is_watertight(),
        topology.components
    );
    io::write_mesh(&decoded.mesh, output.as_ref())?;
    for t in &stages.times {
        println!("  {:<16} {:8.3} s", t.stage, t.seconds);
    }
    println!("wrote {}", PathBuf::from(output).display());
    Ok(())
}
