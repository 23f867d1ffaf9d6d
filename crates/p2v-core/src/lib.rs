//! # p2v-core: pivot-voxel tokens of triangle meshes
//!
//! A mesh becomes one token per surface voxel: the closest surface point of the voxel's centre
//! (the *pivot*) and the inside/outside sign of the centre — 4 numbers that fix a plane. Decoding
//! evaluates those planes at the voxel corners, averages them per grid vertex and runs sparse
//! marching cubes; the result is watertight. See the paper "P2Voxel" §3.1 and `SPEC.md`.
//!
//! ## The common case
//!
//! ```no_run
//! # fn main() -> p2v_core::Result<()> {
//! let (mesh, _report) = p2v_core::io::read_mesh("bunny.obj".as_ref())?.clean()?;
//! let opts = p2v_core::EncodeOptions { preset: "pivot-256".parse()?, ..Default::default() };
//! let tokens = p2v_core::encode(&mesh, &opts)?;
//! tokens.write("bunny.p2v".as_ref())?;
//! let decoded = p2v_core::decode(&tokens, &Default::default())?;
//! assert!(decoded.topology().is_watertight());
//! p2v_core::io::write_mesh(&decoded, "bunny.decoded.obj".as_ref())?;
//! # Ok(()) }
//! ```
//!
//! [`encode::encode_with`] and [`decode::decode_with`] do the same with a [`Stages`] record
//! (per-stage timings and a progress observer) and return what each step did; memory limits
//! are part of the options. [`batch`] encodes folders and lists of files the way `p2v batch`
//! does (inputs, outputs, shards, resuming).
//!
//! ## Layers
//!
//! The data flows one way; each layer imports only the layers above it in this list:
//!
//! ```text
//! error, limits, stages   one error type with kinds; memory estimates; stage timings
//! geom     mesh, normalize, grid, active, closest, winding, curvature, sample
//! io       obj, gltf, stl, ply: the only code that touches a mesh file format
//! format   the .p2v token file and its own metadata records
//! decode   cube → lift → field → crossing → mc
//! repair   watertight conversion
//! encode   sign → pivot → pyramid, refine; policy
//! eval     metrics, diagnostics, grid-SDF baseline
//! batch    datasets: inputs, outputs, shards, resume
//! ```
//!
//! [`twins`] lists the CPU functions that the GPU decoder (`p2v-gpu`) mirrors stage by stage.
#![deny(missing_docs)]

pub mod batch;
pub mod decode;
pub mod encode;
pub mod error;
pub mod eval;
pub mod format;
pub mod geom;
pub mod io;
pub mod limits;
pub mod repair;
pub mod stages;
pub mod twins;

pub use decode::{DecodeOptions, Decoded};
pub use encode::{EncodeOptions, Encoded, Preset};
pub use error::{Error, ErrorKind, Result};
pub use format::TokenSet;
pub use geom::mesh::{CleanOptions, CleanReport, Topology, TriMesh};
pub use geom::normalize::Normalization;
pub use glam;
pub use stages::{StageTime, Stages};

/// Encodes a clean mesh (input frame; see [`TriMesh::clean`]) into tokens: the common case of
/// [`encode::encode_with`], without a source record, timings or progress.
pub fn encode(mesh: &TriMesh, opts: &EncodeOptions) -> Result<TokenSet> {
    Ok(encode::encode_with(mesh, opts, None, &mut Stages::default())?.tokens)
}

/// Decodes tokens into a mesh (in the input's frame unless [`DecodeOptions::normalized`]): the
/// common case of [`decode::decode_with`], without timings or progress.
pub fn decode(tokens: &TokenSet, opts: &DecodeOptions) -> Result<TriMesh> {
    Ok(decode::decode_with(tokens, opts, &mut Stages::default())?.mesh)
}
