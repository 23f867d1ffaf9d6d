//! `p2v info`: what a mesh or token file holds.

use std::path::{Path, PathBuf};

use anyhow::Context;
use p2v_core::{TokenSet, io};

use super::{print_warnings, report_mesh};
use crate::Global;
use crate::report::Report;

/// Describe a mesh (triangles, watertight or not, bounds) or a .p2v token file.
#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:\n  p2v info bunny.obj\n  p2v info bunny.p2v --json")]
pub struct Args {
    /// A mesh file or a .p2v token file.
    file: PathBuf,
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    let is_tokens = args.file.extension().is_some_and(|e| e.eq_ignore_ascii_case("p2v"));
    let report = if is_tokens { token_info(&args.file)? } else { mesh_info(&args.file, global)? };
    report.print(global)?;
    Ok(())
}

fn mesh_info(path: &Path, global: &Global) -> anyhow::Result<Report> {
    let (raw, read) = io::read_mesh_with_report(path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    print_warnings(path, &read);
    let mut report = Report::default();
    report.set("file", path.display().to_string());
    report.set("read", &read);
    report_mesh(&mut report, "as_loaded", &raw);
    let (clean, clean_report) = raw
        .clean_with(&global.clean_options())
        .with_context(|| format!("cannot use {}", path.display()))?;
    report.set("clean", clean_report);
    report_mesh(&mut report, "cleaned", &clean);
    Ok(report)
}

fn token_info(path: &Path) -> anyhow::Result<Report> {
    let tokens = TokenSet::read(path)?;
    let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let mut report = Report::default();
    report.set("file", path.display().to_string());
    report.set("bytes", bytes);
    report.set("tokens", tokens.len());
    report.set("levels", &tokens.meta.levels);
    report.set("tokens_per_level", tokens.tokens_per_level());
    if let Some(map) = &tokens.block_map {
        report.set("blocks_per_axis", map.blocks());
        report.set("blocks_per_level", map.blocks_per_level(tokens.meta.levels.len()));
    }
    report.set("metadata", &tokens.meta);
    Ok(report)
}
