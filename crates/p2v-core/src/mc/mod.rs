//! Marching cubes: from a scalar field sampled on grid vertices (negative inside) to a
//! watertight, outward-wound triangle mesh.
//!
//! [`tables`] holds the per-cell case table every marching-cubes driver in the workspace (CPU and
//! GPU) shares, with the cell's corner and edge numbering.

pub mod tables;
