//! `p2v`: encode meshes into pivot-voxel tokens and decode them back.
//!
//! The binary only parses options, shows progress and reports; the work is `p2v-core`'s.

mod cmd;
mod report;

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use p2v_core::CleanOptions;
use p2v_core::limits::MemoryLimit;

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
  p2v eval bunny.obj bunny.glb                  metrics between two meshes (x10^3)
  p2v analyze fandisk.obj --res 64,128,256      ambiguous voxels per resolution
  p2v report meshes/ --presets pivot-128,pivot-256,grid-sdf-256 -o report/
  p2v rd spot.obj fandisk.obj -o rd/           tokens against p2s, uniform and pyramids at 512
  p2v watertight teapot.obj -o teapot.closed.glb --res 512
  p2v batch meshes/ -o tokens/ --preset pivot-256 --jobs 2
  p2v info bunny.p2v
  p2v vae roundtrip spot.obj -o spot.vae.obj    tokens through the shipped Pyramid VAE";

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
    /// Refuse work whose memory estimate is over SIZE (e.g. 8G, 512M; default: the memory
    /// available when the work starts).
    #[arg(long, global = true, value_name = "SIZE", value_parser = parse_size)]
    max_memory: Option<u64>,
    /// Weld mesh vertices closer than REL times the bounding-box diagonal (0: only equal
    /// positions). The default closes the float noise of CAD exports.
    #[arg(long, global = true, value_name = "REL", default_value_t = CleanOptions::DEFAULT_WELD_TOLERANCE)]
    weld_tolerance: f64,
}

impl Global {
    /// How input meshes are cleaned (`--weld-tolerance`).
    pub fn clean_options(&self) -> CleanOptions {
        CleanOptions { weld_tolerance: self.weld_tolerance }
    }

    /// The memory limit of `--max-memory`.
    pub fn memory_limit(&self) -> MemoryLimit {
        self.max_memory.map_or(MemoryLimit::Available, MemoryLimit::Bytes)
    }
}

/// `SIZE` as bytes: a number with an optional K, M, G or T suffix (powers of 1024; `B`, `iB`
/// and lower case accepted).
fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let digits = t.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(t.len());
    let (number, unit) = t.split_at(digits);
    let scale: u64 =
        match unit.trim().to_ascii_lowercase().trim_end_matches('b').trim_end_matches('i') {
            "" => 1,
            "k" => 1 << 10,
            "m" => 1 << 20,
            "g" => 1 << 30,
            "t" => 1 << 40,
            _ => return Err(format!("{s:?} is not a size such as 512M or 8G")),
        };
    let x: f64 = number.parse().map_err(|_| format!("{s:?} is not a size such as 512M or 8G"))?;
    Ok((x * scale as f64) as u64)
}

#[derive(Debug, Subcommand)]
enum Command {
    Encode(cmd::encode::Args),
    Decode(cmd::decode::Args),
    Roundtrip(cmd::roundtrip::Args),
    Watertight(cmd::watertight::Args),
    Batch(cmd::batch::Args),
    Info(cmd::info::Args),
    Vae(cmd::vae::Args),
    Eval(cmd::eval::Args),
    Analyze(cmd::analyze::Args),
    Report(cmd::report::Args),
    Rd(cmd::rd::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // One piece of work per process: what it keeps goes back to the system at exit. Commands
    // that run many (batch, report, rd, eval) keep the allocator's default, so that one mesh's
    // peak is returned before the next one's check of the memory available.
    match cli.command {
        Command::Encode(_) => large_buffers_from_the_heap(true),
        Command::Decode(_) => large_buffers_from_the_heap(false),
        _ => {}
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", p2v_core::error::chain_line(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}

/// Has glibc's allocator serve large buffers from its heap instead of mapping each one afresh
/// (`M_MMAP_THRESHOLD`), so that a freed buffer's pages serve the next one rather than being
/// unmapped and zeroed again by the kernel on first touch (page faults were a tenth of igea's
/// pivot-512 encode); with `keep_top`, the freed top of the heap is kept for reuse too
/// (`M_TRIM_THRESHOLD`). Measured on igea, 2 threads, best of 8 runs interleaved:
/// - decode, heap only: pivot-512 0.27–0.28 s either way, peak 189 → 147–158 MiB; at 1024
///   1.22 → 1.13 s (576–624 → 602–647 MiB). Keeping the top too made it 189–198 MiB.
/// - encode, both: pivot-512 0.40 → 0.37 s (131 → 139 MiB), pyramid-512 0.88 → 0.85 s,
///   pivot-1024 1.01 → 0.92 s (324 → 375 MiB). The heap alone was as fast as the default.
///
/// `roundtrip` and `watertight` keep the default: either setting made them faster with more
/// memory or the reverse (spot's watertight conversion at 512: 199 → 215 and 247 MiB).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[allow(unsafe_code)]
fn large_buffers_from_the_heap(keep_top: bool) {
    const LIMIT: libc::c_int = 1 << 30;
    // SAFETY: `mallopt` only sets allocator parameters; it is called in `main` before any
    // other thread exists (the thread pool starts with the command).
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, LIMIT);
        if keep_top {
            libc::mallopt(libc::M_TRIM_THRESHOLD, LIMIT);
        }
    }
}

/// Other allocators keep their own policy.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn large_buffers_from_the_heap(_keep_top: bool) {}

fn run(cli: Cli) -> anyhow::Result<()> {
    if let Some(n) = cli.global.threads {
        anyhow::ensure!((1..=1024).contains(&n), "--threads must be between 1 and 1024, got {n}");
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global()?;
    }
    match cli.command {
        Command::Encode(a) => cmd::encode::run(a, &cli.global),
        Command::Decode(a) => cmd::decode::run(a, &cli.global),
        Command::Roundtrip(a) => cmd::roundtrip::run(a, &cli.global),
        Command::Watertight(a) => cmd::watertight::run(a, &cli.global),
        Command::Batch(a) => cmd::batch::run(a, &cli.global),
        Command::Info(a) => cmd::info::run(a, &cli.global),
        Command::Vae(a) => cmd::vae::run(a, &cli.global),
        Command::Eval(a) => cmd::eval::run(a, &cli.global),
        Command::Analyze(a) => cmd::analyze::run(a, &cli.global),
        Command::Report(a) => cmd::report::run(a, &cli.global),
        Command::Rd(a) => cmd::rd::run(a, &cli.global),
    }
}
