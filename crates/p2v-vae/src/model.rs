//! An exported Pyramid VAE (`python/p2v_vae/export.py`): `model.json` and one ONNX encoder and
//! decoder per stage, run by ONNX Runtime on the CPU.
//!
//! - `encoder_R.onnx`: `blocks` f32 `[N, 4, R, R, R]` → `mean`, `logvar` f32 `[N, C_z, 4, 4, 4]`;
//! - `decoder_R.onnx`: `latents` f32 `[N, C_z, 4, 4, 4]` → `prediction` f32 `[N, 6, R, R, R]`.
//!
//! `N` is dynamic; callers batch blocks of one stage. Sessions are created when a stage is first
//! used, one single-threaded session per worker: a batch is split over the workers and each
//! block is computed by one thread, so results do not depend on the batch size or the worker
//! count (checked by the tests).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::Tensor;
use serde::Deserialize;

use crate::blocks::{IN_CHANNELS, OUT_CHANNELS};
use p2v_core::{Error, ErrorKind, Result};

/// The `model.json` format version this build reads.
pub const MODEL_FORMAT_VERSION: u32 = 1;

/// The files of one stage.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct StageFiles {
    /// Encoder graph, relative to the model folder.
    pub encoder: String,
    /// Decoder graph, relative to the model folder.
    pub decoder: String,
}

/// The parts of `model.json` that inference needs.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ModelMeta {
    /// Always `"p2v-vae"`.
    pub format: String,
    /// [`MODEL_FORMAT_VERSION`].
    pub version: u32,
    /// Latent channels `C_z`.
    pub latent_channels: usize,
    /// Latent grid side (4).
    pub latent_res: usize,
    /// Block resolution (as a string key) → files.
    pub stages: BTreeMap<String, StageFiles>,
}

fn model_error(message: impl Into<String>) -> Error {
    Error::new(ErrorKind::Model, message)
}

fn ort_error(what: &str, e: impl std::fmt::Display) -> Error {
    model_error(format!("{what}: {e}"))
}

/// A loaded model folder.
pub struct VaeModel {
    dir: PathBuf,
    /// The model's description.
    pub meta: ModelMeta,
    threads: usize,
    runtime: &'static crate::runtime::Runtime,
    sessions: BTreeMap<(u32, bool), Vec<Session>>,
}

impl VaeModel {
    /// Opens the model in `dir` (reads `model.json`, checks that every listed file exists) and
    /// loads ONNX Runtime ([`crate::runtime::init`]). `threads` is the worker
    /// count (at least 1): that many single-threaded sessions per graph.
    pub fn open(dir: &Path, threads: usize) -> Result<VaeModel> {
        let json_path = dir.join("model.json");
        let text = std::fs::read_to_string(&json_path).map_err(|e| {
            Error::with_source(
                ErrorKind::Model,
                format!("{}: cannot read the VAE model description: {e}", json_path.display()),
                e,
            )
        })?;
        let meta: ModelMeta = serde_json::from_str(&text)
            .map_err(|e| model_error(format!("{}: {e}", json_path.display())))?;
        if meta.format != "p2v-vae" || meta.version != MODEL_FORMAT_VERSION {
            return Err(model_error(format!(
                "{}: format {:?} version {} is not a p2v-vae model of version {MODEL_FORMAT_VERSION}",
                json_path.display(),
                meta.format,
                meta.version
            )));
        }
        for (stage, f) in &meta.stages {
            if stage.parse::<u32>().is_err() {
                return Err(model_error(format!("stage {stage:?} is not a block resolution")));
            }
            for file in [&f.encoder, &f.decoder] {
                if !dir.join(file).is_file() {
                    return Err(model_error(format!("{}: missing", dir.join(file).display())));
                }
            }
        }
        let runtime = crate::runtime::init()?;
        Ok(VaeModel {
            dir: dir.to_path_buf(),
            meta,
            threads: threads.max(1),
            runtime,
            sessions: BTreeMap::new(),
        })
    }

    /// The block resolutions the model has graphs for, ascending.
    pub fn stages(&self) -> Vec<u32> {
        let mut s: Vec<u32> = self.meta.stages.keys().filter_map(|k| k.parse().ok()).collect();
        s.sort_unstable();
        s
    }

    /// Floats per block latent: `C_z · 4³`.
    pub fn latent_len(&self) -> usize {
        self.meta.latent_channels * self.meta.latent_res.pow(3)
    }

    /// The `threads` single-threaded sessions of one graph, created on first use.
    fn sessions(&mut self, res: u32, encoder: bool) -> Result<&mut Vec<Session>> {
        if !self.sessions.contains_key(&(res, encoder)) {
            let files = self.meta.stages.get(&res.to_string()).ok_or_else(|| {
                model_error(format!(
                    "the model has no stage for blocks of {res}³ voxels (it has {:?})",
                    self.stages()
                ))
            })?;
            let path = self.dir.join(if encoder { &files.encoder } else { &files.decoder });
            let mut list = Vec::with_capacity(self.threads);
            for _ in 0..self.threads {
                // One thread per session: ONNX Runtime splits a single block's convolutions
                // across threads in a way that changes the float sums (measured: 1.2e-6 with
                // 2 threads and batch 1), so parallelism comes from sessions, not inside them.
                let session = Session::builder(&self.runtime.environment)
                    .map_err(|e| ort_error("cannot start an ONNX Runtime session", e))?
                    .with_optimization_level(GraphOptimizationLevel::Level3)
                    .map_err(|e| ort_error("session options", e))?
                    .with_intra_threads(1)
                    .map_err(|e| ort_error("session options", e))?
                    .commit_from_file(&path)
                    .map_err(|e| ort_error(&format!("cannot load {}", path.display()), e))?;
                list.push(session);
            }
            self.sessions.insert((res, encoder), list);
        }
        self.sessions
            .get_mut(&(res, encoder))
            .ok_or_else(|| model_error("session cache lost an entry"))
    }

    /// Runs graph (`res`, `encoder`) on `n` items of `input` (`n · item` floats, item shape
    /// `shape`), split into contiguous parts over the sessions in parallel; returns each output
    /// of `outputs` (`per_item` floats per item) for all items in order.
    #[expect(clippy::too_many_arguments, reason = "one private helper for both graphs")]
    fn run_split(
        &mut self,
        res: u32,
        encoder: bool,
        n: usize,
        input: &[f32],
        shape: [usize; 4],
        input_name: &str,
        outputs: &[&str],
        per_item: usize,
    ) -> Result<Vec<Vec<f32>>> {
        let item: usize = shape.iter().product();
        if input.len() != n * item {
            return Err(Error::options(format!(
                "{} floats are not {n} items of {shape:?}",
                input.len()
            )));
        }
        let what = if encoder { "encoder" } else { "decoder" };
        let sessions = self.sessions(res, encoder)?;
        let parts = sessions.len().min(n).max(1);
        let per_part = n.div_ceil(parts);
        let results: Vec<Result<Vec<Vec<f32>>>> = std::thread::scope(|scope| {
            let handles: Vec<_> = sessions
                .iter_mut()
                .zip(input.chunks(per_part * item))
                .map(|(session, chunk)| {
                    scope.spawn(move || -> Result<Vec<Vec<f32>>> {
                        let m = chunk.len() / item;
                        let [c, a, b, d] = shape;
                        let tensor = Tensor::from_array(([m, c, a, b, d], chunk.to_vec()))
                            .map_err(|e| ort_error("input tensor", e))?;
                        let out = session
                            .run(ort::inputs![input_name => tensor])
                            .map_err(|e| ort_error(&format!("{what} {res} failed"), e))?;
                        outputs
                            .iter()
                            .map(|name| {
                                let (_, data) = out[*name]
                                    .try_extract_tensor::<f32>()
                                    .map_err(|e| ort_error(&format!("{what} output {name}"), e))?;
                                if data.len() != m * per_item {
                                    return Err(model_error(format!(
                                        "{what} output {name} has {} floats, not {}",
                                        data.len(),
                                        m * per_item
                                    )));
                                }
                                Ok(data.to_vec())
                            })
                            .collect()
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| Err(model_error(format!("{what} thread panicked"))))
                })
                .collect()
        });
        let mut joined = vec![Vec::with_capacity(n * per_item); outputs.len()];
        for part in results {
            for (all, out) in joined.iter_mut().zip(part?) {
                all.extend_from_slice(&out);
            }
        }
        Ok(joined)
    }

    /// Encodes `n` blocks of `res³` voxels (`blocks`: `n · 4 · res³` floats) into the posterior
    /// means and log-variances (`n · latent_len()` floats each).
    pub fn encode(&mut self, res: u32, n: usize, blocks: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let r = res as usize;
        let len = self.latent_len();
        let mut out = self.run_split(
            res,
            true,
            n,
            blocks,
            [IN_CHANNELS, r, r, r],
            "blocks",
            &["mean", "logvar"],
            len,
        )?;
        let logvar = out.pop().unwrap_or_default();
        let mean = out.pop().unwrap_or_default();
        Ok((mean, logvar))
    }

    /// Decodes `n` latents (`n · latent_len()` floats) into block predictions of `res³` voxels
    /// (`n · 6 · res³` floats: offsets, then the logits of the sign classes −1, 0, +1).
    pub fn decode(&mut self, res: u32, n: usize, latents: &[f32]) -> Result<Vec<f32>> {
        let (cz, side) = (self.meta.latent_channels, self.meta.latent_res);
        let per = OUT_CHANNELS * (res as usize).pow(3);
        let mut out = self.run_split(
            res,
            false,
            n,
            latents,
            [cz, side, side, side],
            "latents",
            &["prediction"],
            per,
        )?;
        Ok(out.pop().unwrap_or_default())
    }
}
