//! The CPU twins of the GPU decoder's stages (`p2v-gpu`, one WGSL file each in `shaders/`): the
//! reference that every stage of the GPU path is tested against, and the host code that the GPU
//! decoder reuses where it re-checks a value or closes cracks on the CPU.
//!
//! | shader | CPU twin |
//! |---|---|
//! | `lift_tokens.wgsl` | [`lift_tokens`] |
//! | `lift_cells.wgsl` | [`lift_cells`] |
//! | `average_field.wgsl` | [`average_field`] |
//! | `crack_candidates.wgsl` | [`crack_candidates`] (then on the host: [`crack_sign_fixes`], [`grow_cracks`]) |
//! | `mc_classify.wgsl` | [`mc_classify`] |
//! | `mc_emit.wgsl` | [`mc_emit`] |
//! | `mc_vertices.wgsl` | [`mc_vertices`] |
//! | `exclusive_scan.wgsl` | [`exclusive_scan`] ([`triangle_offsets`] is one) |
//!
//! Every `f32` that the GPU computes within a margin of a threshold that the CPU decides in
//! `f64` is re-made on the host with the same function, so the meshes are equal.

pub use crate::decode::cube::{CORNER_OFFSETS, cell_case};
pub use crate::decode::field::{
    Averaging, CrackField, CrackRule, Field, FieldOptions, FieldStats, Growth, Planes, ZERO_SNAP,
    average_field, corner_values, crack_candidates, crack_sign_fixes, fix_crack_signs, fixed_cells,
    grow_cracks, growth_value, ring_value, snap_zero,
};
pub use crate::decode::lift::{
    CellPlane, LiftedCells, TokenPlane, check_levels, corner_offset, is_moved, lift_cells,
    lift_token, lift_tokens,
};
pub use crate::decode::mc::{
    McMesh, drop_unsupported, drop_unsupported_triangles, exclusive_scan, mc_classify, mc_emit,
    mc_vertices, triangle_offsets,
};
