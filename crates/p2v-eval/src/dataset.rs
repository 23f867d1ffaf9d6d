//! Every preset on every mesh of a folder: load, check, normalize, diagnose, run, collect.
//!
//! The files of the folder (not its subfolders) are taken in name order. A file that is not a
//! mesh, does not load, or is not watertight is skipped with its reason; a preset that fails on
//! a mesh is listed as a failure and the other presets still run. Meshes are processed in
//! parallel (rayon) unless told otherwise; the results are collected in file order, so
//! everything but the timings is the same whatever the thread count.

use std::path::{Path, PathBuf};
use std::time::Instant;

use p2v_core::eval::diagnostics::{DiagnosticOptions, ambiguity_stats};
use p2v_core::eval::metrics::{MetricOptions, sampling_floor};
use p2v_core::geom::normalize::DEFAULT_MARGIN;
use p2v_core::io::{self, MeshFormat};
use p2v_core::{Error, Normalization, Result, TriMesh};
use rayon::prelude::*;
use serde::Serialize;

use crate::aggregate::{ArtifactSummary, P2sRatio, PresetSummary, p2s_ratios};
use crate::preset::EvalPreset;
use crate::run::{MeshInfo, PresetRun, run_preset};
use crate::scores::Scores;

/// What a report runs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReportOptions {
    /// The presets, in table order.
    pub presets: Vec<EvalPreset>,
    /// Sample counts, seed and thresholds of the metrics.
    pub metrics: MetricOptions,
    /// Resolutions of the ambiguity diagnostics (the artifact plot); empty for none.
    pub analyze_res: Vec<u32>,
    /// Probes and thresholds of the diagnostics.
    pub diagnostics: DiagnosticOptions,
    /// Process several meshes at once (faster); `false` runs one mesh at a time with every
    /// thread, which gives timings free of the other meshes' load.
    pub parallel_meshes: bool,
}

impl Default for ReportOptions {
    fn default() -> Self {
        ReportOptions {
            presets: Vec::new(),
            metrics: MetricOptions::default(),
            analyze_res: vec![64, 128, 256, 512],
            diagnostics: DiagnosticOptions::default(),
            parallel_meshes: true,
        }
    }
}

impl ReportOptions {
    /// Checks that there is a preset, the metric and diagnostic options are valid and every
    /// diagnostic resolution is a valid grid.
    pub fn validate(&self) -> Result<()> {
        if self.presets.is_empty() {
            return Err(Error::options("a report needs at least one preset"));
        }
        self.metrics.validate()?;
        self.diagnostics.validate()?;
        for &r in &self.analyze_res {
            p2v_core::geom::grid::Grid::new(r)?;
        }
        Ok(())
    }

    /// Progress steps per mesh: one per preset and one for the floor and diagnostics.
    pub fn steps_per_mesh(&self) -> u64 {
        self.presets.len() as u64 + 1
    }
}

/// What the progress observer hears.
#[derive(Debug, Clone, Copy)]
pub enum Event<'a> {
    /// A step of a mesh finished (`step` is a preset name or `"floor + diagnostics"`).
    Done {
        /// The mesh's file name.
        mesh: &'a str,
        /// What finished.
        step: &'a str,
    },
    /// A file was skipped; its remaining steps will not come.
    Skipped {
        /// The file's name.
        file: &'a str,
    },
}

/// A file that was not evaluated, and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Skipped {
    /// The file's name.
    pub file: String,
    /// Why, in one line.
    pub reason: String,
}

/// A preset that failed on a mesh.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Failure {
    /// The mesh's file name.
    pub mesh: String,
    /// The preset's name.
    pub preset: String,
    /// The error, in one line.
    pub reason: String,
}

/// Everything a report holds; the writers turn it into files.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DatasetReport {
    /// The folder evaluated.
    pub dir: String,
    /// What ran.
    pub options: ReportOptions,
    /// The meshes evaluated, in file order.
    pub meshes: Vec<MeshInfo>,
    /// One row per mesh and preset that ran: mesh order, then preset order.
    pub runs: Vec<PresetRun>,
    /// Files not evaluated.
    pub skipped: Vec<Skipped>,
    /// Presets that failed on a mesh.
    pub failures: Vec<Failure>,
    /// Means over the meshes, per preset.
    pub summary: Vec<PresetSummary>,
    /// Pooled and mean diagnostics per resolution.
    pub artifacts: Vec<ArtifactSummary>,
    /// p2s of each token preset over the grid-SDF baseline at the same resolution, per mesh.
    pub p2s_ratios: Vec<P2sRatio>,
    /// Wall-clock seconds of the whole run.
    pub wall_seconds: f64,
}

/// The regular files directly in `dir`, sorted by name.
pub fn list_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let path = entry.path();
        if path.is_file() {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

/// Runs the report over `files` (see [`list_files`]) with `observer` told of each step.
pub fn evaluate_files(
    dir: &Path,
    files: &[PathBuf],
    opts: &ReportOptions,
    observer: &(dyn Fn(Event<'_>) + Sync),
) -> Result<DatasetReport> {
    opts.validate()?;
    let start = Instant::now();
    let one = |path: &PathBuf| evaluate_file(path, opts, observer);
    let outcomes: Vec<Outcome> = if opts.parallel_meshes {
        files.par_iter().map(one).collect()
    } else {
        files.iter().map(one).collect()
    };
    let (mut meshes, mut runs, mut skipped, mut failures) = (vec![], vec![], vec![], vec![]);
    for outcome in outcomes {
        match outcome {
            Outcome::Skipped(s) => skipped.push(s),
            Outcome::Evaluated { info, runs: r, failures: f } => {
                meshes.push(info);
                runs.extend(r);
                failures.extend(f);
            }
        }
    }
    let summary = PresetSummary::of_all(&opts.presets, &meshes, &runs);
    let artifacts = ArtifactSummary::of_all(&opts.analyze_res, &meshes);
    let p2s_ratios = p2s_ratios(&runs);
    Ok(DatasetReport {
        dir: dir.display().to_string(),
        options: opts.clone(),
        meshes,
        runs,
        skipped,
        failures,
        summary,
        artifacts,
        p2s_ratios,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

enum Outcome {
    Skipped(Skipped),
    Evaluated { info: MeshInfo, runs: Vec<PresetRun>, failures: Vec<Failure> },
}

fn file_name(path: &Path) -> String {
    path.file_name().map_or_else(|| path.display().to_string(), |n| n.to_string_lossy().into())
}

/// An error and its sources on one line.
fn one_line(e: &Error) -> String {
    p2v_core::error::chain_line(e).replace('\n', " ")
}

/// Loads and cleans `path`, or says why it cannot be evaluated.
fn load(path: &Path) -> std::result::Result<TriMesh, String> {
    MeshFormat::from_path(path).map_err(|e| format!("not a mesh file: {}", one_line(&e)))?;
    let raw = io::read_mesh(path).map_err(|e| format!("cannot read: {}", one_line(&e)))?;
    let (mesh, _) = raw.clean().map_err(|e| format!("cannot use: {}", one_line(&e)))?;
    let topo = mesh.topology();
    if !topo.is_watertight() {
        return Err(format!(
            "not watertight: {} boundary and {} non-manifold edges",
            topo.boundary_edges, topo.non_manifold_edges
        ));
    }
    Ok(mesh)
}

fn evaluate_file(
    path: &Path,
    opts: &ReportOptions,
    observer: &(dyn Fn(Event<'_>) + Sync),
) -> Outcome {
    let file = file_name(path);
    let skip = |reason: String| {
        observer(Event::Skipped { file: &file });
        Outcome::Skipped(Skipped { file: file.clone(), reason })
    };
    let t = Instant::now();
    let mesh = match load(path) {
        Ok(m) => m,
        Err(reason) => return skip(reason),
    };
    let load_seconds = t.elapsed().as_secs_f64();
    let normalization = match Normalization::fit(&mesh, DEFAULT_MARGIN) {
        Ok(n) => n,
        Err(e) => return skip(format!("cannot normalize: {}", one_line(&e))),
    };
    let unit = normalization.apply(&mesh);
    let (floor, artifacts) = rayon::join(
        || sampling_floor(&unit, &opts.metrics),
        || ambiguity_stats(&unit, &opts.analyze_res, &opts.diagnostics),
    );
    let (floor, artifacts) = match (floor, artifacts) {
        (Ok(f), Ok(a)) => (f, a),
        (Err(e), _) | (_, Err(e)) => return skip(format!("cannot measure: {}", one_line(&e))),
    };
    observer(Event::Done { mesh: &file, step: "floor + diagnostics" });
    let info = MeshInfo {
        file: file.clone(),
        triangles: mesh.triangles.len(),
        vertices: mesh.positions.len(),
        normalization,
        floor: Scores::from_comparison(&floor),
        artifacts,
        load_seconds,
    };
    let (mut runs, mut failures) = (Vec::new(), Vec::new());
    for preset in &opts.presets {
        match run_preset(&file, &mesh, &unit, preset, &opts.metrics) {
            Ok(r) => runs.push(r),
            Err(e) => failures.push(Failure {
                mesh: file.clone(),
                preset: preset.name(),
                reason: one_line(&e),
            }),
        }
        observer(Event::Done { mesh: &file, step: &preset.name() });
    }
    Outcome::Evaluated { info, runs, failures }
}
