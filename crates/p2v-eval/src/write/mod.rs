//! A [`DatasetReport`] as files: `results.csv`, `artifacts.csv`, `results.json`, `summary.md`,
//! `tradeoff.svg` and `artifacts.svg`; the rate–distortion view as `rd.csv`, `rd_gaps.csv` and
//! `rd.svg` ([`write_rd`]).
//!
//! Each file is written atomically ([`write_atomic`]): a failed run leaves no half-written
//! file, and an earlier report's file stays whole until the new one replaces it.

mod csv;
mod markdown;
mod plots;
mod rd;

pub use rd::{RD_FILES, write_rd};

use std::path::{Path, PathBuf};

use p2v_core::io::{create_folder, write_atomic};
use p2v_core::{Error, Result};

use crate::dataset::DatasetReport;

/// The files [`write_report`] writes, in order.
pub const REPORT_FILES: [&str; 6] =
    ["results.csv", "artifacts.csv", "results.json", "summary.md", "tradeoff.svg", "artifacts.svg"];

/// Writes every report file into `dir` (created if missing) and returns their paths.
///
/// Every file's content is made before the first one is written, so a report that cannot be
/// drawn writes nothing.
pub fn write_report(report: &DatasetReport, dir: &Path) -> Result<Vec<PathBuf>> {
    let contents: [Vec<u8>; 6] = [
        csv::results(report)?,
        csv::artifacts(report)?,
        serde_json::to_vec_pretty(report)
            .map_err(|e| Error::options(format!("cannot serialize the report: {e}")))?,
        markdown::summary(report).into_bytes(),
        plots::tradeoff(report)?.into_bytes(),
        plots::artifacts(report)?.into_bytes(),
    ];
    create_folder(dir)?;
    let mut written = Vec::new();
    for (name, bytes) in REPORT_FILES.iter().zip(&contents) {
        let path = dir.join(name);
        write_atomic(&path, |w| w.write_all(bytes).map_err(|e| Error::io(&path, e)))?;
        written.push(path);
    }
    Ok(written)
}
