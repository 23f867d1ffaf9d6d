//! # p2v-core: pivot-voxel tokens of triangle meshes
//!
//! A mesh becomes one token per surface voxel: the closest surface point of the voxel's centre
//! (the *pivot*) and the inside/outside sign of the centre — 4 numbers that fix a plane. Decoding
//! evaluates those planes at the voxel corners, averages them per grid vertex and runs sparse
//! marching cubes; the result is watertight. See the paper "P2Voxel" §3.1 and `SPEC.md`.
//!
//! The data flows one way, one module per step:
//!
//! ```text
//! io ─▶ mesh ─▶ normalize ─▶ sign, active ─▶ pivot ─▶ token (.p2v)
//!                                                      │
//!   mesh ◀── mc (sparse marching cubes) ◀── field ◀── lift
//! ```
//!
//! A pyramid's coarse tokens are refined for the decoder's lifting by [`refine`]; tokens that
//! span several decode cells are decoded through [`crossing`], which makes only the cells the
//! surface crosses.
//! [`pipeline`] runs the steps in order with timings; `closest` (BVH closest point) serves
//! queries away from the voxels, [`grid_sdf`] is the exact-distance baseline decoder,
//! `metrics` compares meshes and [`diagnostics`] flags the voxels where one plane is not enough
//! (the paper's appendix A).
//!
//! ```no_run
//! use p2v_core::{io, pipeline::{self, Stages}};
//! # fn main() -> p2v_core::Result<()> {
//! let (mesh, _report) = io::read_mesh("bunny.obj".as_ref())?.clean()?;
//! let opts = pipeline::EncodeOptions { preset: "pivot-256".parse()?, ..Default::default() };
//! let encoded = pipeline::encode(&mesh, &opts, None, &mut Stages::default())?;
//! encoded.tokens.write("bunny.p2v".as_ref())?;
//! let decoded = pipeline::decode(&encoded.tokens, &Default::default(), &mut Stages::default())?;
//! assert!(decoded.mesh.topology().is_watertight());
//! io::write_mesh(&decoded.mesh, "bunny.decoded.obj".as_ref())?;
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

pub mod active;
pub mod closest;
pub mod crossing;
pub mod curvature;
pub mod diagnostics;
pub mod error;
pub mod field;
pub mod grid;
pub mod grid_sdf;
pub mod io;
pub mod lift;
pub mod limits;
pub mod mc;
pub mod mesh;
pub mod metrics;
pub mod normalize;
pub mod pipeline;
pub mod pivot;
pub mod pyramid;
pub mod refine;
pub mod sign;
pub mod token;
pub mod watertight;
pub mod winding;

pub use error::{Error, ErrorKind, Result};
pub use glam;
pub use mesh::{CleanReport, Topology, TriMesh};
pub use normalize::Normalization;
pub use token::TokenSet;
