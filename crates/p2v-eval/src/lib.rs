//! # p2v-eval: how good are the tokens?
//!
//! Runs presets on folders of meshes and reports what came back, in the shape of the P2Voxel
//! paper's tables and figures (SPEC §6, paper tables 1 and 3, figures 5 and 10):
//!
//! ```text
//! folder ─▶ dataset (load, skip, normalize) ─▶ run (encode, decode, metrics) per preset
//!                        │                                 │
//!                        ▼                                 ▼
//!           floor + ambiguity diagnostics         aggregate (means, ratios)
//!                                                          │
//!                                                          ▼
//!                              write: results.csv, artifacts.csv, results.json,
//!                                     summary.md, tradeoff.svg, artifacts.svg
//! ```
//!
//! - [`EvalPreset`]: a `p2v-core` token preset (`pivot-R`, …) or the `grid-sdf-R` baseline
//!   (exact signed distances on the same cells and the same marching cubes).
//! - [`evaluate_meshes`]: two meshes compared in the reference's normalized frame (`p2v eval`).
//! - [`evaluate_files`]: every preset on every mesh of a folder, in parallel (`p2v report`).
//! - [`write_report`]: the report files.
//! - [`rd_curves`], [`write_rd`]: rate–distortion curves of uniform tokens and pyramids decoded
//!   at one resolution, with the area between them (`p2v rd`).
//!
//! Every distance is in the normalized frame of the reference and shown ×10³ (the `_e3`
//! fields). The metrics and diagnostics themselves live in `p2v-core` (`metrics`,
//! `diagnostics`); this crate only orchestrates, aggregates and draws, so `p2v-core` stays free
//! of plotting and CSV dependencies.
//!
//! ```no_run
//! use p2v_eval::{ReportOptions, evaluate_files, list_files, write_report};
//! # fn main() -> p2v_core::Result<()> {
//! let dir = std::path::Path::new("meshes");
//! let opts = ReportOptions {
//!     presets: vec!["pivot-128".parse()?, "pivot-256".parse()?, "grid-sdf-256".parse()?],
//!     ..ReportOptions::default()
//! };
//! let report = evaluate_files(dir, &list_files(dir)?, &opts, &|_| {})?;
//! write_report(&report, "report".as_ref())?;
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

pub mod aggregate;
pub mod dataset;
pub mod preset;
pub mod rd;
pub mod run;
pub mod scores;
pub mod write;

pub use aggregate::{ArtifactSummary, P2sRatio, PresetSummary};
pub use dataset::{
    DatasetReport, Event, Failure, ReportOptions, Skipped, evaluate_files, list_files,
};
pub use preset::{EvalPreset, PresetKind};
pub use rd::{Gap, Method, RdCurves, RdOptions, RdPoint, rd_curves};
pub use run::{MeshInfo, PresetRun, run_preset};
pub use scores::{MeshEvaluation, REPORT_SCALE, Scores, evaluate_meshes};
pub use write::{RD_FILES, REPORT_FILES, write_rd, write_report};
