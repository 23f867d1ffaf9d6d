//! The `.p2v` token file (SPEC §5): a [safetensors](https://github.com/huggingface/safetensors)
//! container that Python reads with `safetensors.numpy.load_file`.
//!
//! | tensor   | dtype | shape    | meaning                                                       |
//! |----------|-------|----------|---------------------------------------------------------------|
//! | `pivots` | F32   | `[N, 3]` | pivot points, normalized frame `[-0.5, 0.5]^3`                |
//! | `signs`  | I8    | `[N]`    | sign of the voxel centre: +1 outside, -1 inside               |
//! | `levels` | U8    | `[N]`    | index into `meta.levels`: the grid resolution of each token   |
//! | `block_map` | U8 | `[B, B, B]` | pyramids only: level index of each macro-block, 255 = empty |
//!
//! Pyramid files carry the allocation map `M` ([`BlockMap`], `B = r_max /
//! block_voxels`), and every token's level equals the level of the block its voxel lies in, so
//! a reader knows every token's level from either tensor.
//! A token's voxel is `floor((pivot + 0.5) * levels[level])`. The metadata is one JSON string
//! under the key `p2v` of the safetensors header ([`TokenMeta`]); a single key keeps the header
//! byte-identical between runs (safetensors writes its metadata map in hash order).
//! Tokens are sorted by level, then voxel key, so equal inputs give equal files.

use std::path::Path;

use glam::Vec3;
use rayon::prelude::*;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, ErrorKind, Result};
use crate::format::BlockMap;
use crate::format::{AllocationRecord, PivotRecord, WatertightRecord};
use crate::geom::grid::MAX_RESOLUTION;
use crate::geom::normalize::Normalization;

/// The token format version this build writes and the only one it reads.
pub const FORMAT_VERSION: u32 = 1;
/// The safetensors metadata key that holds [`TokenMeta`] as JSON.
pub const META_KEY: &str = "p2v";

/// Where the tokens came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceInfo {
    /// The input file's name (no directories).
    pub name: String,
    /// SHA-256 of the input file's bytes, lowercase hex.
    pub sha256: String,
}

impl SourceInfo {
    /// Name and hash of the file at `path`.
    pub fn of_file(path: &Path) -> Result<SourceInfo> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        Ok(SourceInfo::of_bytes(name, &bytes))
    }

    /// Name and hash of in-memory file contents.
    pub fn of_bytes(name: impl Into<String>, bytes: &[u8]) -> SourceInfo {
        let digest = Sha256::digest(bytes);
        let sha256 = digest.iter().map(|b| format!("{b:02x}")).collect();
        SourceInfo { name: name.into(), sha256 }
    }
}

/// The JSON metadata of a token file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TokenMeta {
    /// Always `"p2v"`.
    pub format: String,
    /// [`FORMAT_VERSION`] of the writer.
    pub version: u32,
    /// The preset name, e.g. `pivot-512`.
    pub preset: String,
    /// Grid resolutions of the levels, ascending; each divides the last (`r_max`).
    pub levels: Vec<u32>,
    /// Share of macro-blocks per level (empty for a single level).
    pub ratios: Vec<f64>,
    /// Finest resolution, the default decode resolution.
    pub r_max: u32,
    /// Margin of the normalization, normalized units.
    pub margin: f64,
    /// Input frame → normalized frame.
    pub normalization: Normalization,
    /// The feasibility rules and sign mode the pivots were made with.
    pub pivot: PivotRecord,
    /// The watertight conversion the mesh went through before encoding, if any (absent in
    /// files of meshes encoded as they were).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub watertight: Option<WatertightRecord>,
    /// Pyramids: voxels per macro-block edge at `r_max` (`R_max` of SPEC §4).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub block_voxels: Option<u32>,
    /// Pyramids: how the blocks were scored.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub allocation: Option<AllocationRecord>,
    /// The input file, when known.
    pub source: Option<SourceInfo>,
    /// Version of the tool that wrote the file.
    pub tool_version: String,
}

/// The content of one `.p2v` file.
#[derive(Debug, Clone, PartialEq)]
pub struct TokenSet {
    /// Metadata.
    pub meta: TokenMeta,
    /// Pivot points, normalized frame.
    pub pivots: Vec<Vec3>,
    /// Signs, +1 outside and -1 inside.
    pub signs: Vec<i8>,
    /// Per token, an index into `meta.levels`.
    pub levels: Vec<u8>,
    /// Pyramids: the level of every macro-block.
    pub block_map: Option<BlockMap>,
}

impl TokenSet {
    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.pivots.len()
    }

    /// Whether there are no tokens.
    pub fn is_empty(&self) -> bool {
        self.pivots.is_empty()
    }

    /// Tokens per level, in the order of `meta.levels`.
    pub fn tokens_per_level(&self) -> Vec<usize> {
        let mut counts = vec![0; self.meta.levels.len()];
        for &l in &self.levels {
            if let Some(c) = counts.get_mut(usize::from(l)) {
                *c += 1;
            }
        }
        counts
    }

    /// Checks every invariant a decoder relies on.
    pub fn validate(&self) -> Result<()> {
        let m = &self.meta;
        if m.format != "p2v" {
            return Err(Error::token(format!("not a p2v token file (format {:?})", m.format)));
        }
        if m.version != FORMAT_VERSION {
            return Err(Error::token(format!(
                "token file version {} is not supported (this build reads version {FORMAT_VERSION})",
                m.version
            )));
        }
        let levels_ok = !m.levels.is_empty()
            && m.levels.len() <= 8
            && m.levels.windows(2).all(|w| w[0] < w[1])
            && m.levels
                .iter()
                .all(|&r| (2..=MAX_RESOLUTION).contains(&r) && m.r_max.is_multiple_of(r))
            && m.levels.last() == Some(&m.r_max);
        if !levels_ok {
            return Err(Error::token(format!(
                "levels {:?} with r_max {} are inconsistent (ascending, each dividing r_max, at most {MAX_RESOLUTION})",
                m.levels, m.r_max
            )));
        }
        if !(m.ratios.is_empty() || m.ratios.len() == m.levels.len()) {
            return Err(Error::token("ratios and levels differ in length"));
        }
        if !(m.normalization.scale.is_finite() && m.normalization.scale > 0.0)
            || m.normalization.center.iter().any(|c| !c.is_finite())
        {
            return Err(Error::token("the normalization transform is not finite"));
        }
        // The encoder's own range (`Normalization::fit`): a file that says otherwise was not
        // made by it.
        if !(0.0..0.5).contains(&m.margin) {
            return Err(Error::token(format!("margin {} is not in [0, 0.5)", m.margin)));
        }
        if !m.pivot.is_valid() {
            return Err(Error::token(format!("pivot options out of range: {:?}", m.pivot)));
        }
        let n = self.pivots.len();
        if self.signs.len() != n || self.levels.len() != n {
            return Err(Error::token(format!(
                "tensor lengths differ: {n} pivots, {} signs, {} levels",
                self.signs.len(),
                self.levels.len()
            )));
        }
        if let Some(i) =
            self.pivots.iter().position(|p| !(p.is_finite() && p.abs().max_element() < 0.5))
        {
            return Err(Error::token(format!(
                "pivot {i} ({}) is outside the unit cube",
                self.pivots[i]
            )));
        }
        if let Some(i) = self.signs.iter().position(|&s| s != 1 && s != -1) {
            return Err(Error::token(format!("sign {i} is {}, not ±1", self.signs[i])));
        }
        if let Some(i) = self.levels.iter().position(|&l| usize::from(l) >= m.levels.len()) {
            return Err(Error::token(format!(
                "token {i} has level index {} of {}",
                self.levels[i],
                m.levels.len()
            )));
        }
        self.validate_block_map()
    }

    /// Checks the block map against the levels and every token's level.
    fn validate_block_map(&self) -> Result<()> {
        let m = &self.meta;
        let Some(map) = &self.block_map else {
            return match m.block_voxels {
                Some(_) => Err(Error::token("block_voxels is set but the block map is missing")),
                None => Ok(()),
            };
        };
        let b = map.blocks();
        if m.block_voxels.is_none_or(|v| v == 0 || v * b != m.r_max)
            || m.levels.iter().any(|&r| !r.is_multiple_of(b))
        {
            return Err(Error::token(format!(
                "a block map of {b}³ blocks does not fit levels {:?} with r_max {} and block_voxels {:?}",
                m.levels, m.r_max, m.block_voxels
            )));
        }
        if let Some(i) = map
            .as_slice()
            .iter()
            .position(|&l| l != BlockMap::INACTIVE && usize::from(l) >= m.levels.len())
        {
            return Err(Error::token(format!("block {i} has level index {}", map.as_slice()[i])));
        }
        for (t, (&p, &l)) in self.pivots.iter().zip(&self.levels).enumerate() {
            let r = m.levels[usize::from(l)];
            let voxel = crate::geom::grid::Grid::new(r)?.cell_of(p);
            if map.level_of_voxel(voxel, r) != Some(l) {
                return Err(Error::token(format!(
                    "token {t} (level {r}) lies in a block of another level"
                )));
            }
        }
        Ok(())
    }

    /// The file's bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.validate()?;
        // Written in place, in parallel: collected from iterators byte by byte, igea's pivots
        // at 1024 (41 MB) took twice as long (this function: 83 → 66 ms).
        let mut pivots = vec![0u8; 12 * self.pivots.len()];
        pivots.par_chunks_mut(12).zip(&self.pivots).for_each(|(out, p)| {
            for (bytes, x) in out.chunks_exact_mut(4).zip(p.to_array()) {
                bytes.copy_from_slice(&x.to_le_bytes());
            }
        });
        let signs: Vec<u8> = self.signs.iter().map(|&s| s as u8).collect();
        let n = self.len();
        let view = |dtype, shape, data| {
            TensorView::new(dtype, shape, data)
                .map_err(|e| Error::with_source(ErrorKind::TokenFormat, "cannot build tensor", e))
        };
        let mut tensors = vec![
            ("levels", view(Dtype::U8, vec![n], &self.levels[..])?),
            ("pivots", view(Dtype::F32, vec![n, 3], &pivots[..])?),
            ("signs", view(Dtype::I8, vec![n], &signs[..])?),
        ];
        if let Some(map) = &self.block_map {
            let b = map.blocks() as usize;
            tensors.insert(0, ("block_map", view(Dtype::U8, vec![b, b, b], map.as_slice())?));
        }
        let meta = serde_json::to_string(&self.meta)
            .map_err(|e| Error::with_source(ErrorKind::TokenFormat, "cannot encode metadata", e))?;
        let info = std::collections::HashMap::from([(META_KEY.to_string(), meta)]);
        safetensors::serialize(tensors, Some(info))
            .map_err(|e| Error::with_source(ErrorKind::TokenFormat, "cannot serialize tokens", e))
    }

    /// Parses and validates a token file's bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<TokenSet> {
        let bad = |what: &str| Error::token(what.to_string());
        let st = SafeTensors::deserialize(bytes).map_err(|e| {
            Error::with_source(
                ErrorKind::TokenFormat,
                format!("not a readable safetensors file: {e}"),
                e,
            )
        })?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::with_source(ErrorKind::TokenFormat, "unreadable header", e))?;
        let meta_json =
            header.metadata().as_ref().and_then(|m| m.get(META_KEY)).ok_or_else(|| {
                bad("the safetensors header has no p2v metadata: not a p2v token file")
            })?;
        let version: Option<u32> = serde_json::from_str::<serde_json::Value>(meta_json)
            .ok()
            .and_then(|v| v.get("version")?.as_u64())
            .and_then(|v| u32::try_from(v).ok());
        if let Some(v) = version.filter(|&v| v != FORMAT_VERSION) {
            return Err(Error::token(format!(
                "token file version {v} is not supported (this build reads version {FORMAT_VERSION})"
            )));
        }
        let meta: TokenMeta = serde_json::from_str(meta_json).map_err(|e| {
            Error::with_source(ErrorKind::TokenFormat, format!("bad p2v metadata: {e}"), e)
        })?;
        let tensor = |name: &str, dtype: Dtype, width: usize| -> Result<&[u8]> {
            let t = st.tensor(name).map_err(|_| bad(&format!("missing tensor {name:?}")))?;
            let shape_ok = match width {
                1 => t.shape().len() == 1,
                w => t.shape().len() == 2 && t.shape()[1] == w,
            };
            if t.dtype() != dtype || !shape_ok {
                return Err(bad(&format!(
                    "tensor {name:?} is {:?} {:?}, expected {dtype:?} with {width} column(s)",
                    t.dtype(),
                    t.shape()
                )));
            }
            Ok(t.data())
        };
        let pivots = tensor("pivots", Dtype::F32, 3)?
            .chunks_exact(12)
            .map(|c| {
                let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
                Vec3::new(f(0), f(4), f(8))
            })
            .collect();
        let signs = tensor("signs", Dtype::I8, 1)?.iter().map(|&b| b as i8).collect();
        let levels = tensor("levels", Dtype::U8, 1)?.to_vec();
        let block_map = match st.tensor("block_map") {
            Err(_) => None,
            Ok(t) => {
                let shape = t.shape();
                if t.dtype() != Dtype::U8
                    || shape.len() != 3
                    || shape.iter().any(|&d| d != shape[0])
                {
                    return Err(bad(&format!(
                        "tensor \"block_map\" is {:?} {:?}, expected U8 [B, B, B]",
                        t.dtype(),
                        shape
                    )));
                }
                let b = u32::try_from(shape[0]).map_err(|_| bad("block map too large"))?;
                Some(BlockMap::new(b, t.data().to_vec())?)
            }
        };
        let set = TokenSet { meta, pivots, signs, levels, block_map };
        set.validate()?;
        Ok(set)
    }

    /// Writes the file atomically (temporary file + rename): a failure leaves no partial file.
    pub fn write(&self, path: &Path) -> Result<()> {
        let bytes = self.to_bytes()?;
        crate::io::write_atomic(path, |w| w.write_all(&bytes).map_err(|e| Error::io(path, e)))
    }

    /// Reads and validates the file at `path`.
    pub fn read(path: &Path) -> Result<TokenSet> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        TokenSet::from_bytes(&bytes)
            .map_err(|e| Error::new(e.kind(), format!("{}: {e}", path.display())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn sample() -> TokenSet {
        TokenSet {
            meta: TokenMeta {
                format: "p2v".into(),
                version: FORMAT_VERSION,
                preset: "pivot-8".into(),
                levels: vec![8],
                ratios: vec![],
                r_max: 8,
                margin: 1.0 / 64.0,
                normalization: Normalization::identity(),
                pivot: PivotRecord {
                    wall_eps: 1e-3,
                    center_eps: 1e-2,
                    pocs_iterations: 8,
                    sign: crate::format::SignMode::Pseudonormal,
                    plane: crate::format::PlaneRule::Closest,
                },
                watertight: None,
                block_voxels: None,
                allocation: None,
                source: Some(SourceInfo::of_bytes("x.obj", b"abc")),
                tool_version: "test".into(),
            },
            pivots: vec![Vec3::new(0.01, -0.2, 0.3), Vec3::new(0.1, 0.1, 0.1)],
            signs: vec![1, -1],
            levels: vec![0, 0],
            block_map: None,
        }
    }

    #[test]
    fn round_trips_and_is_deterministic() {
        let t = sample();
        let bytes = t.to_bytes().expect("serialize");
        assert_eq!(bytes, t.to_bytes().expect("serialize again"));
        assert_eq!(TokenSet::from_bytes(&bytes).expect("parse"), t);
        assert_eq!(
            t.meta.source.as_ref().map(|s| s.sha256.as_str()),
            Some("ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad")
        );
    }

    #[test]
    fn rejects_truncated_foreign_and_inconsistent_files() {
        let t = sample();
        let bytes = t.to_bytes().expect("serialize");
        for cut in [0, 7, 8, 50, bytes.len() - 1] {
            assert!(TokenSet::from_bytes(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        let mut v2 = t.clone();
        v2.meta.version = 2;
        let needle = br#"\"version\":1"#;
        let at = bytes.windows(needle.len()).position(|w| w == needle).expect("version in header");
        let mut other = bytes.clone();
        other[at + needle.len() - 1] = b'2';
        let err = TokenSet::from_bytes(&other).expect_err("version 2");
        assert!(err.to_string().contains("version 2"), "{err}");
        assert!(v2.to_bytes().is_err());
        let mut bad_sign = t.clone();
        bad_sign.signs[0] = 0;
        assert!(bad_sign.to_bytes().is_err());
        for margin in [-1.0, 0.5, f64::NAN] {
            let mut bad_margin = t.clone();
            bad_margin.meta.margin = margin;
            assert!(bad_margin.validate().is_err(), "margin {margin}");
        }
        let mut outside = t;
        outside.pivots[1].x = 0.7;
        assert!(outside.validate().is_err());
    }
}
