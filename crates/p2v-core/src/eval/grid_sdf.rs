//! The grid-SDF baseline decoder (SPEC §6): exact signed distances at the corners of the same
//! active cells as the tokens, then the same sparse marching cubes.
//!
//! It needs the mesh at decode time and stores 8 shared floats per cell where a token stores 4
//! numbers, so it is a reference, not a tokenizer: the quality that pivot tokens should come
//! close to, and the test oracle of the decoder. With exact values no crack can appear (a sign
//! change across a face means the surface crosses that face, so the cell behind it is active)
//! except through rounding where the surface passes within `f32` precision of a grid vertex;
//! the same crack closing as the token decoder mends those, with exact values for new vertices.
//!
//! Cost: one closest-point and one winding-number query per grid vertex, `O(V log T)`, parallel.

use crate::geom::active::ActiveVoxels;
use crate::geom::closest::MeshBvh;
use glam::UVec3;

use crate::decode::field::{Field, FieldOptions, close_cracks};
use crate::decode::mc::{drop_unsupported, sparse_mc};
use crate::geom::mesh::TriMesh;
use crate::geom::winding::{WindingNumber, WindingTree};

/// The exact signed-distance field (normalized units, negative inside) of the mesh behind `bvh`
/// and `winding` (normalized frame) on the corners of the active voxels `active`. The sign is
/// the winding number's (inside where `w ≥ 1/2`), right even where a mesh folds or
/// self-intersects and the pseudonormal is not.
pub fn grid_sdf_field(active: &ActiveVoxels, bvh: &MeshBvh, winding: &WindingTree) -> Field {
    let grid = active.grid;
    // A corner of an active voxel is within one voxel diagonal of the surface.
    let reach = (3.0 * grid.h() * grid.h() * 1.01) as f32;
    let sdf = |v: UVec3| {
        let x = grid.vertex_pos(v).as_vec3();
        let hit = bvh.closest(x, reach).or_else(|| bvh.closest(x, f32::INFINITY))?;
        let sign = if winding.is_inside(x) { -1.0 } else { 1.0 };
        Some(sign * hit.dist_sq.sqrt())
    };
    let mut field = Field::from_fn(grid, active.keys.clone(), |v| sdf(v).unwrap_or(f32::INFINITY));
    close_cracks(&mut field, &FieldOptions::default(), None, sdf);
    field
}

/// Decodes with exact signed distances: the baseline mesh, normalized frame.
pub fn grid_sdf_mesh(active: &ActiveVoxels, bvh: &MeshBvh, winding: &WindingTree) -> TriMesh {
    let field = grid_sdf_field(active, bvh, winding);
    drop_unsupported(&sparse_mc(&field), &field).0
}
