//! # p2v-vae: Pyramid VAE inference for pivot-voxel tokens
//!
//! The Pyramid VAE (paper §3.3, appendix D; SPEC §7) compresses each active macro-block of a
//! token set into a `4³ × C_z` Gaussian latent and decodes it back. It is trained in Python
//! (`python/p2v_vae`) and exported to ONNX; this crate runs the export through ONNX Runtime
//! (the `ort` crate, library loaded at run time, see [`runtime`]), keeping `ort` out of
//! `p2v-core`.
//!
//! ```text
//! TokenSet ─▶ blocks (4×R³ per macro-block) ─▶ encoder_R.onnx ─▶ Latents (.safetensors)
//! Latents ─▶ decoder_R.onnx (6×R³) ─▶ blocks::tokens_of_prediction ─▶ TokenSet
//! ```
//!
//! - [`blocks`]: the block tensors, the exact twin of `python/p2v_vae/blocks.py`;
//! - [`model`]: a model folder (`model.json`, `encoder_R.onnx`, `decoder_R.onnx`, `weights.bin`);
//! - [`latents`]: the latent file;
//! - [`codec`]: tokens ↔ latents, blocks batched per stage;
//! - [`runtime`]: finding `libonnxruntime`.
//!
//! ```no_run
//! use p2v_vae::{codec, model::VaeModel};
//! # fn main() -> p2v_core::Result<()> {
//! let tokens = p2v_core::TokenSet::read("bunny.p2v".as_ref())?;
//! let mut model = VaeModel::open("models/vae-small".as_ref(), 2)?;
//! let (latents, _) = codec::encode_tokens(&mut model, "vae-small", &tokens, None, 64)?;
//! let (back, _) = codec::decode_latents(&mut model, &latents, 64)?;
//! back.write("bunny.vae.p2v".as_ref())?;
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

pub mod blocks;
pub mod codec;
pub mod latents;
pub mod model;
pub mod runtime;

/// The model shipped in the repository, trained on this project's test meshes (see its README).
pub const SHIPPED_MODEL_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/vae-small");

/// Token metadata for unit tests: the given levels (ratios split evenly when there are
/// several), identity normalization, default pivot options.
#[cfg(test)]
pub(crate) fn test_token_meta(levels: Vec<u32>) -> p2v_core::format::TokenMeta {
    let n = levels.len();
    p2v_core::format::TokenMeta {
        format: "p2v".into(),
        version: p2v_core::format::FORMAT_VERSION,
        preset: "test".into(),
        r_max: *levels.last().expect("a level"),
        ratios: if n > 1 { vec![1.0 / n as f64; n] } else { vec![] },
        levels,
        margin: 1.0 / 64.0,
        normalization: p2v_core::Normalization::identity(),
        pivot: p2v_core::encode::pivot::PivotOptions::default().into(),
        watertight: None,
        block_voxels: None,
        allocation: None,
        source: None,
        tool_version: "test".into(),
    }
}
