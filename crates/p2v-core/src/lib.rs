//! # p2v-core: pivot-voxel tokens of triangle meshes
//!
//! The data flows one way, one module per step:
//!
//! ```text
//! io ─▶ mesh ─▶ normalize ─▶ closest (BVH) ─▶ active ─▶ pivot ─▶ token (.p2v)
//!                                                                   │
//!        mesh ◀── mc (sparse marching cubes) ◀── field ◀── lift ◀───┘
//! ```
//!
//! `metrics` compares meshes; `grid_sdf` is the exact-distance baseline decoder.
#![deny(missing_docs)]

pub mod closest;
pub mod error;
pub mod grid;
pub mod io;
pub mod mesh;
pub mod normalize;
pub mod sign;

pub use error::{Error, ErrorKind, Result};
pub use glam;
pub use mesh::{CleanReport, Topology, TriMesh};
pub use normalize::Normalization;
