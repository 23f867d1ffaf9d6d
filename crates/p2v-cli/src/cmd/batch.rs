//! `p2v batch`: a folder or a list of meshes → one `.p2v` file each, several files at a time,
//! resumable, and split into shards for job schedulers.
//!
//! - **Inputs** are sorted by their relative path (to the folder, or to the deepest folder that
//!   holds every listed file), so every machine sees the same list; `--shard K/N` takes the
//!   files at positions `K, K + N, K + 2N, …` of it.
//! - **Outputs** mirror the relative paths under the output folder with the extension replaced
//!   by `.p2v` (`chairs/a.obj` → `chairs/a.p2v`); where two inputs of one folder differ only by
//!   extension, both keep it (`a.obj.p2v`, `a.ply.p2v`).
//! - **Resuming**: an output that reads as a valid token file made from the same input bytes
//!   (SHA-256) with the same options is kept and not redone. Every output is written to a
//!   temporary file and renamed, and the temporary files a killed run left behind for this
//!   shard's outputs are removed, so no partial file survives a `kill -9`.
//! - **`--check`** decodes each new token file and fails the input when the decode is not
//!   watertight, so that a dataset holds only tokens that decode closed.
//! - **Failures** never stop the other files (a panic included); each is one JSON line of
//!   `failures.jsonl` (`failures-K-of-N.jsonl` for a shard), rewritten at the end of every run,
//!   and the exit code is non-zero when any file failed.
//! - **Determinism**: each output depends only on its input and the options, not on `--jobs`,
//!   `--threads` or the order files finish in.

use std::collections::HashMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Component, Path, PathBuf};
use std::str::FromStr;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::Context;
use p2v_core::io::{self, MeshFormat};
use p2v_core::limits::MemoryLimit;
use p2v_core::pipeline::{DecodeOptions, EncodeOptions, Stages, decode, encode};
use p2v_core::pivot::PivotOptions;
use p2v_core::token::SourceInfo;
use p2v_core::{Error, TokenSet};
use serde_json::json;

use super::{EncodeArgs, load_mesh};
use crate::Global;
use crate::report::{Progress, Report};

/// Encode every mesh of a folder or list into .p2v token files, several at a time; resumable,
/// and shardable across machines.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  p2v batch meshes/ -o tokens/ --preset pivot-256 --jobs 2\n  p2v batch list.txt -o tokens/ --watertight --shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT"
)]
pub struct Args {
    /// A folder of meshes (searched recursively for .obj, .gltf, .glb, .stl, .ply; hidden
    /// entries skipped) or a text file listing mesh paths, one a line, relative to the list's
    /// folder (blank lines and lines starting with # are skipped).
    input: PathBuf,
    /// Output folder: one .p2v per input at the input's relative path, and failures.jsonl.
    #[arg(short, long)]
    output: PathBuf,
    #[command(flatten)]
    encode: EncodeArgs,
    /// Files encoded at the same time; they share the --threads pool and the memory.
    #[arg(long, value_name = "N", default_value_t = 2)]
    jobs: usize,
    /// Encode only shard K of N (K counts from 0): the files at positions K, K+N, K+2N, … of
    /// the sorted list.
    #[arg(long, value_name = "K/N")]
    shard: Option<Shard>,
    /// Decode every new token file and fail the input (writing nothing) when the decode is not
    /// watertight.
    #[arg(long)]
    check: bool,
}

/// Why `--check` failed a file.
#[derive(Debug)]
struct CheckFailed(String);

impl std::fmt::Display for CheckFailed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for CheckFailed {}

/// One of `count` deterministic parts of the input list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    index: usize,
    count: usize,
}

impl FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Shard, String> {
        let bad = || format!("{s:?} is not K/N with 0 <= K < N (e.g. 0/8)");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) =
            (k.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

/// One input and where its tokens go.
struct Item {
    input: PathBuf,
    /// The input's path relative to the dataset root, `/`-separated: its name in reports.
    key: String,
    output: PathBuf,
}

/// What became of one input.
enum Outcome {
    Encoded { tokens: usize, winding_chosen: bool },
    UpToDate,
    Failed { kind: String, error: String },
}

pub fn run(args: Args, global: &Global) -> anyhow::Result<()> {
    anyhow::ensure!((1..=256).contains(&args.jobs), "--jobs must be 1..=256, got {}", args.jobs);
    let opts = args.encode.options()?;
    let all = list_inputs(&args.input)?;
    let listed = all.len();
    let items: Vec<Item> = assign_outputs(all, &args.output)
        .into_iter()
        .enumerate()
        .filter(|(i, _)| args.shard.is_none_or(|s| i % s.count == s.index))
        .map(|(_, item)| item)
        .collect();
    std::fs::create_dir_all(&args.output)
        .with_context(|| format!("cannot create {}", args.output.display()))?;

    // Each job may use its share of the limit (of the memory available when the batch starts).
    let limit = global.memory_limit().share(args.jobs);
    let start = Instant::now();
    let progress = Progress::counter(global, "batch", items.len());
    let next = AtomicUsize::new(0);
    let failed = AtomicUsize::new(0);
    let outcomes: Mutex<Vec<Option<Outcome>>> =
        Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..args.jobs.min(items.len()) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(item) = items.get(i) else { break };
                    let outcome = process_guarded(item, &args, &opts, &limit);
                    if matches!(outcome, Outcome::Failed { .. }) {
                        failed.fetch_add(1, Ordering::Relaxed);
                    }
                    if let Ok(mut all) = outcomes.lock() {
                        all[i] = Some(outcome);
                    }
                    let f = failed.load(Ordering::Relaxed);
                    progress.advance(if f > 0 { format!("{f} failed") } else { String::new() });
                }
            });
        }
    });
    progress.finish();
    let seconds = start.elapsed().as_secs_f64();
    let outcomes = outcomes.into_inner().map_err(|_| anyhow::anyhow!("a worker panicked"))?;

    let failures_path = args.output.join(match args.shard {
        Some(s) => format!("failures-{}-of-{}.jsonl", s.index, s.count),
        None => "failures.jsonl".to_string(),
    });
    let (mut encoded, mut up_to_date, mut tokens, mut winding) = (0, 0, 0, 0);
    let mut failures = String::new();
    for (item, outcome) in items.iter().zip(&outcomes) {
        match outcome {
            Some(Outcome::Encoded { tokens: n, winding_chosen }) => {
                encoded += 1;
                tokens += n;
                winding += usize::from(*winding_chosen);
            }
            Some(Outcome::UpToDate) => up_to_date += 1,
            Some(Outcome::Failed { kind, error }) => {
                let line = json!({
                    "input": item.key,
                    "path": item.input.display().to_string(),
                    "kind": kind,
                    "error": error,
                });
                failures.push_str(&format!("{line}\n"));
            }
            None => failures.push_str(&format!(
                "{}\n",
                json!({"input": item.key, "kind": "internal", "error": "not processed"})
            )),
        }
    }
    let failed = items.len() - encoded - up_to_date;
    io::write_atomic(&failures_path, |w| {
        w.write_all(failures.as_bytes()).map_err(|e| Error::io(&failures_path, e))
    })
    .with_context(|| format!("cannot write {}", failures_path.display()))?;

    let mut report = Report::default();
    report.set("input", args.input.display().to_string());
    report.set("output", args.output.display().to_string());
    report.set("preset", opts.preset.name());
    report.set("watertight", opts.watertight);
    report.set("listed", listed);
    if let Some(s) = args.shard {
        report.set("shard", format!("{}/{}", s.index, s.count));
    }
    report.set("files", items.len());
    report.set("encoded", encoded);
    report.set("up_to_date", up_to_date);
    report.set("failed", failed);
    report.set("winding_signs_chosen", winding);
    report.set("tokens", tokens);
    report.set("jobs", args.jobs);
    report.set("seconds", seconds);
    report.set("files_per_minute", (encoded + failed) as f64 / (seconds / 60.0).max(1e-9));
    report.set("failures", failures_path.display().to_string());
    report.print(global);
    anyhow::ensure!(
        failed == 0,
        "{failed} of {} files failed: see {}",
        items.len(),
        failures_path.display()
    );
    Ok(())
}

/// [`process`] with every error and panic turned into [`Outcome::Failed`].
fn process_guarded(item: &Item, args: &Args, opts: &EncodeOptions, limit: &MemoryLimit) -> Outcome {
    match catch_unwind(AssertUnwindSafe(|| process(item, args, opts, limit))) {
        Ok(Ok(outcome)) => outcome,
        Ok(Err(e)) => Outcome::Failed {
            kind: if e.downcast_ref::<CheckFailed>().is_some() {
                "decode not watertight".to_string()
            } else {
                e.chain()
                    .find_map(|c| c.downcast_ref::<Error>())
                    .map_or_else(|| "other".to_string(), |e| e.kind().to_string())
            },
            error: format!("{e:#}"),
        },
        Err(payload) => Outcome::Failed {
            kind: "internal error".to_string(),
            error: format!(
                "panic: {}",
                payload
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_default()
            ),
        },
    }
}

/// Encodes one input unless its output is up to date.
fn process(
    item: &Item,
    args: &Args,
    opts: &EncodeOptions,
    limit: &MemoryLimit,
) -> anyhow::Result<Outcome> {
    io::remove_stale_temp_files(&item.output)?;
    if up_to_date(item, opts, args.encode.sign_given()) {
        return Ok(Outcome::UpToDate);
    }
    let mut stages = Stages::default();
    let (mesh, _) = load_mesh(&item.input, &mut stages)?;
    let mut opts = EncodeOptions { memory_limit: *limit, ..opts.clone() };
    let winding_chosen = args.encode.choose_sign(&mesh, &mut opts).is_some();
    let source = SourceInfo::of_file(&item.input)?;
    let encoded = encode(&mesh, &opts, Some(source), &mut stages)
        .with_context(|| format!("cannot encode {}", item.input.display()))?;
    if args.check {
        let dopts = DecodeOptions { memory_limit: *limit, ..DecodeOptions::default() };
        let decoded = decode(&encoded.tokens, &dopts, &mut stages)
            .with_context(|| format!("cannot decode the tokens of {}", item.input.display()))?;
        let topo = decoded.mesh.topology();
        if !topo.is_watertight() {
            return Err(CheckFailed(format!(
                "the decode of the tokens has {} boundary and {} non-manifold edges",
                topo.boundary_edges, topo.non_manifold_edges
            ))
            .into());
        }
    }
    if let Some(dir) = item.output.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    encoded.tokens.write(&item.output)?;
    Ok(Outcome::Encoded { tokens: encoded.tokens.len(), winding_chosen })
}

/// Whether `item.output` is a valid token file made from the current bytes of `item.input`
/// with `opts` (the sign mode only counts when it was given: otherwise it depends on the mesh).
fn up_to_date(item: &Item, opts: &EncodeOptions, sign_given: bool) -> bool {
    let Ok(tokens) = TokenSet::read(&item.output) else { return false };
    let Ok(source) = SourceInfo::of_file(&item.input) else { return false };
    let m = &tokens.meta;
    let pivot =
        if sign_given { opts.pivot } else { PivotOptions { sign: m.pivot.sign, ..opts.pivot } };
    m.preset == opts.preset.name()
        && m.margin == opts.margin
        && m.pivot == pivot
        && m.watertight == opts.watertight
        && m.source.as_ref().is_some_and(|s| s.sha256 == source.sha256)
}

/// The mesh files of a folder (recursively) or of a list file, as (path, relative path),
/// sorted by relative path without duplicates.
fn list_inputs(input: &Path) -> anyhow::Result<Vec<(PathBuf, PathBuf)>> {
    let meta =
        std::fs::metadata(input).with_context(|| format!("cannot read {}", input.display()))?;
    let mut found = Vec::new();
    if meta.is_dir() {
        walk(input, Path::new(""), &mut found)?;
    } else {
        let text = std::fs::read_to_string(input)
            .with_context(|| format!("cannot read the list {}", input.display()))?;
        let base = input.parent().unwrap_or(Path::new(""));
        let paths: Vec<PathBuf> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(|l| lexical(&base.join(l)))
            .collect();
        let root = common_folder(&paths);
        found = paths
            .into_iter()
            .map(|p| {
                let rel =
                    p.strip_prefix(&root).map(Path::to_path_buf).unwrap_or_else(|_| p.clone());
                (p, rel)
            })
            .collect();
    }
    found.sort_by(|a, b| a.1.cmp(&b.1));
    found.dedup_by(|a, b| a.1 == b.1);
    Ok(found)
}

/// Adds the mesh files under `dir` (relative path `rel`) to `out`.
fn walk(dir: &Path, rel: &Path, out: &mut Vec<(PathBuf, PathBuf)>) -> anyhow::Result<()> {
    let entries =
        std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))?;
    for entry in entries {
        let entry = entry.with_context(|| format!("cannot list {}", dir.display()))?;
        let name = entry.file_name();
        if name.to_string_lossy().starts_with('.') {
            continue;
        }
        let path = entry.path();
        let rel = rel.join(&name);
        if path.is_dir() {
            walk(&path, &rel, out)?;
        } else if MeshFormat::from_path(&path).is_ok() {
            out.push((path, rel));
        }
    }
    Ok(())
}

/// `path` with `.` and `..` resolved lexically.
fn lexical(path: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in path.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir
                if !matches!(out.components().next_back(), None | Some(Component::ParentDir)) =>
            {
                out.pop();
            }
            other => out.push(other),
        }
    }
    out
}

/// The deepest folder that holds every path of `paths`.
fn common_folder(paths: &[PathBuf]) -> PathBuf {
    let mut root: Option<Vec<Component<'_>>> = None;
    for p in paths {
        let dir: Vec<Component<'_>> =
            p.parent().map(|d| d.components().collect()).unwrap_or_default();
        root = Some(match root {
            None => dir,
            Some(r) => r.iter().zip(&dir).take_while(|(a, b)| a == b).map(|(a, _)| *a).collect(),
        });
    }
    root.unwrap_or_default().iter().collect()
}

/// The output path of each input under `out_dir`: its relative path with the extension
/// replaced by `p2v`, or with `.p2v` appended where another input of its folder has the same
/// stem.
fn assign_outputs(inputs: Vec<(PathBuf, PathBuf)>, out_dir: &Path) -> Vec<Item> {
    let mut taken: HashMap<PathBuf, usize> = HashMap::new();
    for (_, rel) in &inputs {
        *taken.entry(rel.with_extension("p2v")).or_default() += 1;
    }
    inputs
        .into_iter()
        .map(|(input, rel)| {
            let plain = rel.with_extension("p2v");
            let out = if taken[&plain] > 1 {
                let mut name = rel.clone().into_os_string();
                name.push(".p2v");
                PathBuf::from(name)
            } else {
                plain
            };
            let key = rel
                .components()
                .map(|c| c.as_os_str().to_string_lossy())
                .collect::<Vec<_>>()
                .join("/");
            Item { input, key, output: out_dir.join(out) }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_and_reject_nonsense() {
        assert_eq!("3/8".parse::<Shard>(), Ok(Shard { index: 3, count: 8 }));
        for bad in ["8/8", "1/0", "x/2", "3", "-1/4"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn outputs_keep_the_extension_only_where_stems_collide() {
        let inputs = ["a.obj", "a.ply", "b.glb", "sub/a.obj"]
            .map(|p| (PathBuf::from("/in").join(p), PathBuf::from(p)))
            .to_vec();
        let outs: Vec<PathBuf> =
            assign_outputs(inputs, Path::new("/out")).into_iter().map(|i| i.output).collect();
        let want = ["/out/a.obj.p2v", "/out/a.ply.p2v", "/out/b.p2v", "/out/sub/a.p2v"];
        assert_eq!(outs, want.map(PathBuf::from).to_vec());
    }

    #[test]
    fn list_paths_are_relative_to_their_common_folder() {
        let paths = ["/data/x/1/a.obj", "/data/x/2/b.obj", "/data/x/c.obj"].map(PathBuf::from);
        assert_eq!(common_folder(&paths), PathBuf::from("/data/x"));
        assert_eq!(lexical(Path::new("/data/x/./1/../c.obj")), PathBuf::from("/data/x/c.obj"));
        assert_eq!(lexical(Path::new("../a/./b.obj")), PathBuf::from("../a/b.obj"));
    }
}
