//! `p2v`: encode meshes into pivot-voxel tokens and decode them back.
//!
//! The binary only parses options, shows progress and reports; the work is `p2v-core`'s.

mod cmd;
mod report;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Pivot-voxel tokens: a triangle mesh in, compact tokens out, and a watertight mesh back.
#[derive(Debug, Parser)]
#[command(name = "p2v", version, about, long_about = None, after_help = EXAMPLES)]
struct Cli {
    #[command(flatten)]
    global: Global,
    #[command(subcommand)]
    command: Command,
}

const EXAMPLES: &str = "\
Examples:
  p2v roundtrip                                 encode + decode the bundled mesh, print a report
  p2v encode bunny.obj -o bunny.p2v --preset pivot-256
  p2v decode bunny.p2v -o bunny.glb
  p2v info bunny.p2v
  p2v vae roundtrip spot.obj -o spot.vae.obj     tokens through the shipped Pyramid VAE";

/// Options every command takes.
#[derive(Debug, clap::Args)]
pub struct Global {
    /// Worker threads (default: all cores). Results do not depend on it.
    #[arg(long, global = true, value_name = "N")]
    threads: Option<usize>,
    /// Print the report as JSON on stdout (no progress display).
    #[arg(long, global = true)]
    json: bool,
    /// No progress display.
    #[arg(long, short, global = true)]
    quiet: bool,
}

#[derive(Debug, Subcommand)]
enum Command {
    Encode(cmd::encode::Args),
    Decode(cmd::decode::Args),
    Roundtrip(cmd::roundtrip::Args),
    Info(cmd::info::Args),
    Vae(cmd::vae::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    if let Some(n) = cli.global.threads {
        anyhow::ensure!((1..=1024).contains(&n), "--threads must be between 1 and 1024, got {n}");
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global()?;
    }
    match cli.command {
        Command::Encode(a) => cmd::encode::run(a, &cli.global),
        Command::Decode(a) => cmd::decode::run(a, &cli.global),
        Command::Roundtrip(a) => cmd::roundtrip::run(a, &cli.global),
        Command::Info(a) => cmd::info::run(a, &cli.global),
        Command::Vae(a) => cmd::vae::run(a, &cli.global),
    }
}
