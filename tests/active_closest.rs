//! The per-voxel closest points found from the active voxels' own triangle lists equal the
//! BVH's global query (same distance, same triangle).

use p2v_core::geom::active::ActiveVoxels;
use p2v_core::geom::closest::{MeshBvh, PreparedTriangles};
use p2v_core::geom::grid::{Grid, unpack};
use p2v_core::geom::normalize::{DEFAULT_MARGIN, Normalization};
use p2v_tests::load;

#[test]
fn local_closest_points_equal_the_bvh_on_real_meshes() {
    for (name, res) in [("spot.obj", 64), ("fandisk.obj", 64)] {
        let mesh = load(name);
        let unit = Normalization::fit(&mesh, DEFAULT_MARGIN).expect("fit").apply(&mesh);
        let grid = Grid::new(res).expect("grid");
        let active = ActiveVoxels::find(&unit, grid);
        let (tris, bvh) = (PreparedTriangles::new(&unit), MeshBvh::build(&unit));
        for v in 0..active.len() {
            let c = grid.cell_center(unpack(active.keys[v])).as_vec3();
            let local = active.closest_hit(&tris, v);
            let global = bvh.closest(c, f32::INFINITY).expect("a closest point");
            assert_eq!(
                (local.dist_sq, local.triangle),
                (global.dist_sq, global.triangle),
                "{name} voxel {v}"
            );
        }
    }
}
