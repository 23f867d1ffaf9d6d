//! Datasets: a folder or a list of meshes → one `.p2v` file each, several files at a time,
//! resumable, and split into shards for job schedulers. `p2v batch` is a thin layer over this
//! module; an asset pipeline that embeds the crate does the same with [`plan`] and [`run`].
//!
//! - **Inputs** are sorted by their relative path (to the folder, or to the deepest folder that
//!   holds every listed file), so every machine sees the same list; a [`Shard`] `K/N` takes the
//!   files at positions `K, K + N, K + 2N, …` of it.
//! - **Outputs** mirror the relative paths under the output folder with the extension replaced
//!   by `.p2v` (`chairs/a.obj` → `chairs/a.p2v`); where two inputs of one folder differ only by
//!   extension, both keep it (`a.obj.p2v`, `a.ply.p2v`).
//! - **Resuming**: an output that reads as a valid token file made from the same input bytes
//!   (SHA-256) with the same options is kept and not redone ([`up_to_date`]). Every output is
//!   written to a temporary file and renamed, and the temporary files a killed run left behind
//!   for an output are removed first, so no partial file survives a `kill -9`.
//! - **Checking** ([`BatchOptions::check`]) decodes each new token file and fails the input when
//!   the decode is not watertight, so that a dataset holds only tokens that decode closed.
//! - **Failures** never stop the other files (a panic included); each becomes an
//!   [`Outcome::Failed`] with a kind and a one-line message, [`failures_jsonl`] their report.
//! - **Determinism**: each output depends only on its input and the options, not on the number
//!   of jobs or threads or the order files finish in.
//!
//! Cost: one encode per input that is not up to date, `jobs` of them at a time; listing is
//! linear in the folder's entries.

use std::collections::HashMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Component, Path, PathBuf};
use std::str::FromStr;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::decode::{DecodeOptions, decode_with};
use crate::encode::pivot::PivotOptions;
use crate::encode::policy::choose_sign;
use crate::encode::{EncodeOptions, encode_with};
use crate::error::{Error, Result};
use crate::format::{SourceInfo, TokenSet};
use crate::geom::mesh::CleanOptions;
use crate::io::{self, MeshFormat};
use crate::stages::Stages;

/// One of `count` deterministic parts of the input list: the files at positions `index`,
/// `index + count`, … of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// Which part, from 0.
    pub index: usize,
    /// How many parts.
    pub count: usize,
}

impl Shard {
    /// The items of this shard: those at positions `index`, `index + count`, … of `items`.
    pub fn select<T>(&self, items: Vec<T>) -> Vec<T> {
        items.into_iter().skip(self.index).step_by(self.count).collect()
    }

    /// The name of this shard's failure report: `failures-K-of-N.jsonl`.
    pub fn failures_file(shard: Option<Shard>) -> String {
        match shard {
            Some(s) => format!("failures-{}-of-{}.jsonl", s.index, s.count),
            None => "failures.jsonl".to_string(),
        }
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = Error;

    /// `K/N` with `0 <= K < N`.
    fn from_str(s: &str) -> Result<Shard> {
        let bad = || Error::options(format!("{s:?} is not K/N with 0 <= K < N (e.g. 0/8)"));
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
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Item {
    /// The mesh file.
    pub input: PathBuf,
    /// The input's path relative to the dataset root, `/`-separated: its name in reports.
    pub key: String,
    /// The token file.
    pub output: PathBuf,
}

/// What became of one input.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// Tokens written.
    Encoded {
        /// How many.
        tokens: usize,
        /// Whether [`choose_sign`] chose winding-number signs for the mesh.
        winding_chosen: bool,
        /// What the reader tolerated in the file ([`io::ReadReport::warnings`]).
        warnings: Vec<String>,
    },
    /// A valid output of the same input and options was there already.
    UpToDate,
    /// Nothing written.
    Failed {
        /// The error's kind ([`crate::ErrorKind`]'s name, `decode not watertight` or
        /// `internal error` for a panic).
        kind: String,
        /// One line: what, where, why.
        error: String,
    },
}

/// How [`run`] encodes each input.
#[derive(Debug, Clone, Default)]
pub struct BatchOptions {
    /// The encoder's options; their memory limit is each job's.
    pub encode: EncodeOptions,
    /// Whether the sign mode of `encode` is the user's (`false`: [`choose_sign`] picks it per
    /// mesh, and a kept output may have either mode).
    pub sign_given: bool,
    /// Decode every new token file and fail the input, writing nothing, when the decode is not
    /// watertight.
    pub check: bool,
    /// Files encoded at the same time, at least 1.
    pub jobs: usize,
    /// How each mesh is cleaned. Token files do not record it, so a kept output may have been
    /// made with another weld tolerance.
    pub clean: CleanOptions,
}

/// The inputs of a folder (searched recursively for the mesh formats [`io`] reads, hidden
/// entries skipped) or of a list file (one path a line, relative to the list's folder; blank
/// lines and lines starting with `#` skipped), sorted, with their outputs under `out_dir`
/// ([`Shard::select`] takes one shard of them).
pub fn plan(input: &Path, out_dir: &Path) -> Result<Vec<Item>> {
    Ok(assign_outputs(list_inputs(input)?, out_dir))
}

/// Encodes every item, `opts.jobs` at a time, and returns their outcomes in item order;
/// `done(i, outcome)` is told as each one ends (for a progress display).
pub fn run(
    items: &[Item],
    opts: &BatchOptions,
    done: impl Fn(usize, &Outcome) + Sync,
) -> Vec<Outcome> {
    let next = AtomicUsize::new(0);
    let outcomes: Mutex<Vec<Option<Outcome>>> =
        Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..opts.jobs.clamp(1, items.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(item) = items.get(i) else { break };
                    let outcome = encode_item(item, opts);
                    done(i, &outcome);
                    if let Ok(mut all) = outcomes.lock() {
                        all[i] = Some(outcome);
                    }
                }
            });
        }
    });
    let outcomes = outcomes.into_inner().unwrap_or_else(|poisoned| poisoned.into_inner());
    outcomes
        .into_iter()
        .map(|o| {
            o.unwrap_or_else(|| Outcome::Failed {
                kind: "internal error".to_string(),
                error: "not processed".to_string(),
            })
        })
        .collect()
}

/// Encodes one item unless its output is up to date, with every error and panic turned into
/// [`Outcome::Failed`].
pub fn encode_item(item: &Item, opts: &BatchOptions) -> Outcome {
    match catch_unwind(AssertUnwindSafe(|| try_encode_item(item, opts))) {
        Ok(Ok(outcome)) => outcome,
        Ok(Err(Failure::Check(error))) => {
            Outcome::Failed { kind: "decode not watertight".to_string(), error }
        }
        Ok(Err(Failure::Error(e))) => {
            Outcome::Failed { kind: e.kind().to_string(), error: e.to_string() }
        }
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

/// Why [`try_encode_item`] wrote nothing.
enum Failure {
    Error(Error),
    Check(String),
}

impl From<Error> for Failure {
    fn from(e: Error) -> Failure {
        Failure::Error(e)
    }
}

fn try_encode_item(item: &Item, opts: &BatchOptions) -> std::result::Result<Outcome, Failure> {
    io::remove_stale_temp_files(&item.output)?;
    if up_to_date(item, &opts.encode, opts.sign_given) {
        return Ok(Outcome::UpToDate);
    }
    let within = |what: &str, e: Error| e.context(format!("{what} {}", item.input.display()));
    let (raw, read) =
        io::read_mesh_with_report(&item.input).map_err(|e| within("cannot read", e))?;
    let (mesh, clean) = raw.clean_with(&opts.clean).map_err(|e| within("cannot use", e))?;
    let mut encode = opts.encode.clone();
    let winding_chosen = !opts.sign_given && choose_sign(&clean.topology, &mut encode).is_some();
    let source = SourceInfo::of_file(&item.input)?;
    let mut stages = Stages::default();
    let encoded = encode_with(&mesh, &encode, Some(source), &mut stages)
        .map_err(|e| within("cannot encode", e))?;
    if opts.check {
        let dopts = DecodeOptions { memory_limit: encode.memory_limit, ..DecodeOptions::default() };
        let decoded = decode_with(&encoded.tokens, &dopts, &mut stages)
            .map_err(|e| within("cannot decode the tokens of", e))?;
        let topo = decoded.mesh.topology();
        if !topo.is_watertight() {
            return Err(Failure::Check(format!(
                "the decode of the tokens has {} boundary and {} non-manifold edges",
                topo.boundary_edges, topo.non_manifold_edges
            )));
        }
    }
    if let Some(dir) = item.output.parent() {
        crate::io::create_folder(dir)?;
    }
    encoded.tokens.write(&item.output)?;
    Ok(Outcome::Encoded { tokens: encoded.tokens.len(), winding_chosen, warnings: read.warnings })
}

/// Whether `item.output` is a valid token file made from the current bytes of `item.input`
/// with `opts` (the sign mode only counts when it was given: otherwise it depends on the mesh).
pub fn up_to_date(item: &Item, opts: &EncodeOptions, sign_given: bool) -> bool {
    let Ok(tokens) = TokenSet::read(&item.output) else { return false };
    let Ok(source) = SourceInfo::of_file(&item.input) else { return false };
    let m = &tokens.meta;
    let pivot =
        if sign_given { opts.pivot } else { PivotOptions { sign: m.pivot.sign, ..opts.pivot } };
    m.preset == opts.preset.name()
        && m.margin == opts.margin
        && m.pivot == pivot.into()
        && m.watertight == opts.watertight.map(Into::into)
        && m.source.as_ref().is_some_and(|s| s.sha256 == source.sha256)
}

/// The failure report of a run: one JSON line per failed item (`input`, `path`, `kind`,
/// `error`), in item order.
pub fn failures_jsonl(items: &[Item], outcomes: &[Outcome]) -> String {
    let mut out = String::new();
    for (item, outcome) in items.iter().zip(outcomes) {
        if let Outcome::Failed { kind, error } = outcome {
            let line = serde_json::json!({
                "input": item.key,
                "path": item.input.display().to_string(),
                "kind": kind,
                "error": error,
            });
            out.push_str(&format!("{line}\n"));
        }
    }
    out
}

/// The mesh files of a folder (recursively) or of a list file, as (path, relative path),
/// sorted by relative path without duplicates.
fn list_inputs(input: &Path) -> Result<Vec<(PathBuf, PathBuf)>> {
    let meta = std::fs::metadata(input).map_err(|e| Error::io(input, e))?;
    let mut found = Vec::new();
    if meta.is_dir() {
        walk(input, Path::new(""), &mut found)?;
    } else {
        let text = std::fs::read_to_string(input).map_err(|e| Error::io(input, e))?;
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
fn walk(dir: &Path, rel: &Path, out: &mut Vec<(PathBuf, PathBuf)>) -> Result<()> {
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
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
        assert_eq!("3/8".parse::<Shard>().ok(), Some(Shard { index: 3, count: 8 }));
        for bad in ["8/8", "1/0", "x/2", "3", "-1/4"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
        let items: Vec<usize> = (0..10).collect();
        assert_eq!(Shard { index: 2, count: 3 }.select(items.clone()), [2, 5, 8]);
        let shards: Vec<Vec<usize>> =
            (0..4).map(|index| Shard { index, count: 4 }.select(items.clone())).collect();
        assert_eq!(shards.concat().len(), items.len(), "the shards partition the list");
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
