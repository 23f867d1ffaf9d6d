//! Evaluation: mesh-to-mesh metrics ([`metrics`]: Chamfer, F-score, EMD, point-to-surface,
//! the sampling floor), the appendix-A ambiguity flags ([`diagnostics`]) and the exact-SDF
//! baseline decoder ([`grid_sdf`]). The top layer: nothing of the pipeline depends on it.

pub mod diagnostics;
pub mod grid_sdf;
pub mod metrics;
