//! Geometry the rest of the crate stands on: the triangle mesh ([`mesh`]: validation, welding,
//! topology), the input frame ↔ unit cube map ([`normalize`]), the voxel grid and packed keys
//! ([`grid`]), the voxels a surface touches with their triangles ([`active`]: the encoder's
//! active voxels, the conversion's band, the baseline's cells), closest points over a BVH
//! ([`closest`]), generalized winding numbers ([`winding`]) and the exact ones of closed meshes
//! ([`ray_winding`]), discrete mean curvature ([`curvature`]) and area-uniform surface samples
//! ([`sample`]).
//!
//! The bottom layer: it imports nothing of the crate but [`crate::error`]. Costs are in each
//! module's docs.

pub mod active;
pub mod closest;
pub mod curvature;
pub mod grid;
pub mod mesh;
pub mod normalize;
pub mod ray_winding;
pub mod sample;
pub mod winding;
