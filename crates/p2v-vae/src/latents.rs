//! The latent file (`latents.safetensors`): one Gaussian posterior per active macro-block, and
//! what is needed to turn the decoded blocks back into a token file.
//!
//! | tensor         | dtype | shape               | meaning                                   |
//! |----------------|-------|---------------------|-------------------------------------------|
//! | `mean`         | F32   | `[K, C_z, 4, 4, 4]` | posterior mean per block                  |
//! | `logvar`       | F32   | `[K, C_z, 4, 4, 4]` | posterior log-variance per block          |
//! | `blocks`       | U32   | `[K, 3]`            | block index (block-grid units, x y z)     |
//! | `block_levels` | U8    | `[K]`               | index into the tokens' `levels` (the map M) |
//! | `cells`        | U8    | `[K, ⌈S³/8⌉]`       | pyramids with a map: the block's map cells (bits) |
//!
//! A macro-block position holds one block per level it has tokens of. A pyramid's allocation
//! map can be finer than the VAE's blocks (budgeted `pyramid-512`: cells of 8 finest voxels,
//! `S = 4` per macro-block edge of 32); bit `(i S + j) S + k` of a block's `cells` (bit `n % 8`
//! of byte `n / 8`) says that map cell `(i, j, k)` of the macro-block has the block's level. The
//! decoder rebuilds the map from these bits and keeps only the tokens that fall in their own
//! level's cells, so the decoded file has the source's map: 8 bytes per block instead of the
//! `(r_max / 8)³` bytes of the whole map.
//!
//! The JSON metadata under the key `p2v_vae` ([`LatentMeta`]) holds the block grid, the latent
//! shape, the model's name and the token metadata (levels, normalization, pivot options) of
//! the tokens that were encoded. Blocks are in the order of [`crate::blocks::Blocks`].

use std::collections::HashMap;
use std::path::Path;

use glam::UVec3;
use p2v_core::format::TokenMeta;
use p2v_core::{Error, ErrorKind, Result};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::blocks::block_resolution;

/// The metadata key of latent files.
pub const LATENT_META_KEY: &str = "p2v_vae";
/// The latent file version this build writes (version 1, without `cells`, is read too).
pub const LATENT_FORMAT_VERSION: u32 = 2;

/// JSON metadata of a latent file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatentMeta {
    /// Always `"p2v-latents"`.
    pub format: String,
    /// [`LATENT_FORMAT_VERSION`].
    pub version: u32,
    /// Macro-blocks per axis, `B`.
    pub blocks_per_axis: u32,
    /// Latent channels `C_z`.
    pub latent_channels: usize,
    /// Latent grid side (4).
    pub latent_res: usize,
    /// Name of the model folder that made the latents.
    pub model: String,
    /// Pyramids with an allocation map: map cells per macro-block edge, `S` (module docs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cells_per_axis: Option<u32>,
    /// The metadata of the encoded tokens.
    pub tokens: TokenMeta,
}

/// The content of a latent file.
#[derive(Debug, Clone, PartialEq)]
pub struct Latents {
    /// Metadata.
    pub meta: LatentMeta,
    /// Posterior means, `K · C_z · 4³` floats.
    pub mean: Vec<f32>,
    /// Posterior log-variances, same layout.
    pub logvar: Vec<f32>,
    /// Block index per block.
    pub blocks: Vec<UVec3>,
    /// Level index per block.
    pub block_levels: Vec<u8>,
    /// Map cells per block, [`Latents::cell_bytes`] bytes each (module docs); empty without a
    /// map.
    pub cells: Vec<u8>,
}

fn bad(what: impl Into<String>) -> Error {
    Error::new(ErrorKind::TokenFormat, what)
}

impl Latents {
    /// Number of blocks.
    pub fn len(&self) -> usize {
        self.blocks.len()
    }

    /// Whether there are no blocks.
    pub fn is_empty(&self) -> bool {
        self.blocks.is_empty()
    }

    /// Floats per block latent.
    pub fn latent_len(&self) -> usize {
        self.meta.latent_channels * self.meta.latent_res.pow(3)
    }

    /// Bytes of map cells per block: `⌈S³ / 8⌉`, 0 without a map.
    pub fn cell_bytes(&self) -> usize {
        self.meta.cells_per_axis.map_or(0, |s| (s as usize).pow(3).div_ceil(8))
    }

    /// Whether map cell `c` (`(i S + j) S + k`) of block `b` has the block's level.
    pub fn has_cell(&self, b: usize, c: usize) -> bool {
        self.cells[b * self.cell_bytes() + c / 8] & (1 << (c % 8)) != 0
    }

    /// The block resolution of block `b`.
    pub fn block_res(&self, b: usize) -> Result<u32> {
        let level = self.meta.tokens.levels[usize::from(self.block_levels[b])];
        block_resolution(level, self.meta.blocks_per_axis)
    }

    /// Checks the invariants a decoder relies on.
    pub fn validate(&self) -> Result<()> {
        let m = &self.meta;
        if m.format != "p2v-latents" || !(1..=LATENT_FORMAT_VERSION).contains(&m.version) {
            return Err(bad(format!(
                "format {:?} version {} is not p2v-latents version 1 to {LATENT_FORMAT_VERSION}",
                m.format, m.version
            )));
        }
        let k = self.blocks.len();
        if self.block_levels.len() != k
            || self.mean.len() != k * self.latent_len()
            || self.logvar.len() != self.mean.len()
            || self.cells.len() != k * self.cell_bytes()
        {
            return Err(bad("tensor sizes of the latent file differ"));
        }
        let t = &m.tokens;
        match (t.block_voxels, m.cells_per_axis) {
            (None, None) => {}
            (Some(v), Some(s))
                if s > 0
                    && u64::from(v) * u64::from(s) * u64::from(m.blocks_per_axis)
                        == u64::from(t.r_max) => {}
            _ => {
                return Err(bad(format!(
                    "map cells per block {:?} do not fit a map of {:?} voxels per cell, r_max {} and {} blocks per axis",
                    m.cells_per_axis, t.block_voxels, t.r_max, m.blocks_per_axis
                )));
            }
        }
        if let Some(b) =
            self.block_levels.iter().position(|&l| usize::from(l) >= m.tokens.levels.len())
        {
            return Err(bad(format!("block {b} has level index {}", self.block_levels[b])));
        }
        if let Some(b) = self.blocks.iter().position(|b| b.max_element() >= m.blocks_per_axis) {
            return Err(bad(format!(
                "block {} is outside the block grid of {}",
                self.blocks[b], m.blocks_per_axis
            )));
        }
        for b in 0..k {
            self.block_res(b)?;
        }
        let mut seen: Vec<([u32; 3], u8)> =
            self.blocks.iter().zip(&self.block_levels).map(|(b, &l)| (b.to_array(), l)).collect();
        seen.sort_unstable();
        if seen.windows(2).any(|w| w[0] == w[1]) {
            return Err(bad("a block appears twice at one level in the latent file"));
        }
        if self.mean.iter().chain(&self.logvar).any(|x| !x.is_finite()) {
            return Err(bad("the latent file holds non-finite values"));
        }
        Ok(())
    }

    /// The file's bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.validate()?;
        let k = self.len();
        let (cz, s) = (self.meta.latent_channels, self.meta.latent_res);
        let f32s = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let (mean, logvar) = (f32s(&self.mean), f32s(&self.logvar));
        let blocks: Vec<u8> =
            self.blocks.iter().flat_map(|b| b.to_array()).flat_map(u32::to_le_bytes).collect();
        let view = |dtype, shape, data| {
            TensorView::new(dtype, shape, data)
                .map_err(|e| Error::with_source(ErrorKind::TokenFormat, "cannot build tensor", e))
        };
        let mut tensors = vec![
            ("block_levels", view(Dtype::U8, vec![k], &self.block_levels[..])?),
            ("blocks", view(Dtype::U32, vec![k, 3], &blocks[..])?),
            ("logvar", view(Dtype::F32, vec![k, cz, s, s, s], &logvar[..])?),
            ("mean", view(Dtype::F32, vec![k, cz, s, s, s], &mean[..])?),
        ];
        if self.meta.cells_per_axis.is_some() {
            tensors.push(("cells", view(Dtype::U8, vec![k, self.cell_bytes()], &self.cells[..])?));
        }
        let meta = serde_json::to_string(&self.meta)
            .map_err(|e| Error::with_source(ErrorKind::TokenFormat, "cannot encode metadata", e))?;
        let info = HashMap::from([(LATENT_META_KEY.to_string(), meta)]);
        safetensors::serialize(tensors, Some(info))
            .map_err(|e| Error::with_source(ErrorKind::TokenFormat, "cannot serialize latents", e))
    }

    /// Parses and validates a latent file's bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Latents> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| {
            Error::with_source(
                ErrorKind::TokenFormat,
                format!("not a readable safetensors file: {e}"),
                e,
            )
        })?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::with_source(ErrorKind::TokenFormat, "unreadable header", e))?;
        let json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(LATENT_META_KEY))
            .ok_or_else(|| bad("no p2v_vae metadata: not a latent file"))?;
        let meta: LatentMeta =
            serde_json::from_str(json).map_err(|e| bad(format!("bad latent metadata: {e}")))?;
        let tensor = |name: &str, dtype: Dtype, rank: usize| -> Result<&[u8]> {
            let t = st.tensor(name).map_err(|_| bad(format!("missing tensor {name:?}")))?;
            if t.dtype() != dtype || t.shape().len() != rank {
                return Err(bad(format!("tensor {name:?} is {:?} {:?}", t.dtype(), t.shape())));
            }
            Ok(t.data())
        };
        let f32s = |d: &[u8]| -> Vec<f32> {
            d.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
        };
        let u32s: Vec<u32> = tensor("blocks", Dtype::U32, 2)?
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let latents = Latents {
            mean: f32s(tensor("mean", Dtype::F32, 5)?),
            logvar: f32s(tensor("logvar", Dtype::F32, 5)?),
            blocks: u32s.chunks_exact(3).map(|c| UVec3::new(c[0], c[1], c[2])).collect(),
            block_levels: tensor("block_levels", Dtype::U8, 1)?.to_vec(),
            cells: if meta.cells_per_axis.is_some() {
                tensor("cells", Dtype::U8, 2)?.to_vec()
            } else {
                Vec::new()
            },
            meta,
        };
        latents.validate()?;
        Ok(latents)
    }

    /// Writes the file atomically.
    pub fn write(&self, path: &Path) -> Result<()> {
        let bytes = self.to_bytes()?;
        p2v_core::io::write_atomic(path, |w| w.write_all(&bytes).map_err(|e| Error::io(path, e)))
    }

    /// Reads and validates the file at `path`.
    pub fn read(path: &Path) -> Result<Latents> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Latents::from_bytes(&bytes)
            .map_err(|e| Error::new(e.kind(), format!("{}: {e}", path.display())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Latents {
        Latents {
            meta: LatentMeta {
                format: "p2v-latents".into(),
                version: LATENT_FORMAT_VERSION,
                blocks_per_axis: 16,
                latent_channels: 2,
                latent_res: 4,
                model: "test".into(),
                cells_per_axis: None,
                tokens: crate::test_token_meta(vec![512]),
            },
            mean: (0..256).map(|i| i as f32 * 0.5).collect(),
            logvar: vec![-1.0; 256],
            blocks: vec![UVec3::new(1, 2, 3), UVec3::new(15, 0, 7)],
            block_levels: vec![0, 0],
            cells: Vec::new(),
        }
    }

    #[test]
    fn map_cells_round_trip_and_must_fit_the_map() {
        // Levels 256/512 with cells of 8 voxels at 512: S = 32 / 8 = 4, 8 bytes per block.
        let mut l = sample();
        l.meta.tokens = crate::test_token_meta(vec![256, 512]);
        l.meta.tokens.block_voxels = Some(8);
        l.meta.cells_per_axis = Some(4);
        l.block_levels = vec![1, 0];
        l.cells = (0..16).collect();
        assert_eq!(l.cell_bytes(), 8);
        let back = Latents::from_bytes(&l.to_bytes().expect("bytes")).expect("parse");
        assert_eq!(back, l);
        assert!(l.has_cell(0, 8) && !l.has_cell(0, 9) && l.has_cell(1, 3));
        let mut same_place = l.clone();
        same_place.blocks[1] = same_place.blocks[0];
        same_place.validate().expect("one block per level in one place");
        same_place.block_levels[1] = 1;
        assert!(same_place.validate().is_err(), "the same block twice");
        let mut wrong_s = l.clone();
        wrong_s.meta.cells_per_axis = Some(2);
        wrong_s.cells.truncate(2);
        assert!(wrong_s.validate().is_err(), "2 cells of 8 voxels do not make 32");
        let mut no_cells = l;
        no_cells.meta.cells_per_axis = None;
        no_cells.cells.clear();
        assert!(no_cells.validate().is_err(), "a map needs cells");
    }

    #[test]
    fn round_trips_and_rejects_broken_files() {
        let l = sample();
        let bytes = l.to_bytes().expect("bytes");
        assert_eq!(Latents::from_bytes(&bytes).expect("parse"), l);
        assert_eq!(l.block_res(1).expect("res"), 32);
        for cut in [0, 10, bytes.len() - 1] {
            assert!(Latents::from_bytes(&bytes[..cut]).is_err());
        }
        let mut outside = l.clone();
        outside.blocks[0].x = 16;
        assert!(outside.to_bytes().is_err());
        let mut twice = l.clone();
        twice.blocks[1] = twice.blocks[0];
        assert!(twice.validate().is_err());
        let mut short = l.clone();
        short.mean.pop();
        assert!(short.validate().is_err());
        let mut nan = l;
        nan.logvar[3] = f32::NAN;
        assert!(nan.validate().is_err());
    }
}
