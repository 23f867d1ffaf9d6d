//! Where the surface is a plane, the tokens reproduce it exactly (to float precision) and the
//! ambiguity diagnostics flag nothing.

use p2v_core::TriMesh;
use p2v_core::encode::sign::Pseudonormals;
use p2v_core::eval::diagnostics::{AmbiguityStats, DiagnosticOptions, ambiguity};
use p2v_core::geom::active::ActiveVoxels;
use p2v_core::geom::closest::MeshBvh;
use p2v_core::geom::grid::{Grid, unpack};
use p2v_core::glam::{DMat3, DVec3, Vec3};
use p2v_core::{
    DecodeOptions, EncodeOptions, Preset, Stages, decode::decode_with, encode::encode_with,
};

/// Allowed distance of a decoded vertex from its cube face, relative to the cube's half size:
/// f32 pivots near |p| = 0.5 carry ~6e-8 of rounding, which tilts each plane's normal by about
/// ulp / |c - p| and moves corner values by ~1e-7 of the unit cube.
const PLANE_TOL: f64 = 1e-5;
/// Vertices this many voxels from a cube edge are "away from the edges".
const EDGE_BAND_VOXELS: f64 = 2.5;

/// The cube `[-half, half]³` rotated by `rot`, 12 outward triangles.
fn rotated_cube(rot: DMat3, half: f64) -> TriMesh {
    let positions = (0..8)
        .map(|i| {
            let p = DVec3::new((i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64) * 2.0
                - 1.0;
            (rot * (p * half)).as_vec3()
        })
        .collect::<Vec<Vec3>>();
    let quads =
        [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
    let triangles = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
    TriMesh::new(positions, triangles).expect("cube")
}

#[test]
fn a_rotated_cube_decodes_with_its_faces_exact_away_from_edges() {
    let rot = DMat3::from_axis_angle(DVec3::new(1.0, 2.0, 3.0).normalize(), 0.7);
    let cube = rotated_cube(rot, 1.0);
    let res = 64;
    let opts = EncodeOptions { preset: Preset::Pivot { res }, ..EncodeOptions::default() };
    let encoded = encode_with(&cube, &opts, None, &mut Stages::default()).expect("encode");
    let decoded = decode_with(&encoded.tokens, &DecodeOptions::default(), &mut Stages::default())
        .expect("decode");
    assert!(decoded.mesh.topology().is_watertight());

    let voxel = 1.0 / (f64::from(res) * encoded.tokens.meta.normalization.scale);
    let inv = rot.transpose();
    let (mut checked, mut worst) = (0, 0.0f64);
    for p in &decoded.mesh.positions {
        let q = inv * p.as_dvec3();
        let a = q.abs();
        let axis = if a.x >= a.y && a.x >= a.z {
            0
        } else if a.y >= a.z {
            1
        } else {
            2
        };
        let others_inside =
            (0..3).filter(|&b| b != axis).all(|b| a[b] < 1.0 - EDGE_BAND_VOXELS * voxel);
        if others_inside {
            checked += 1;
            worst = worst.max((a[axis] - 1.0).abs());
        }
    }
    println!("rotated cube at {res}: {checked} face vertices, worst plane distance {worst:.3e}");
    assert!(checked > 1000, "only {checked} vertices away from edges");
    assert!(worst < PLANE_TOL, "a face vertex is {worst:e} off its plane");
}

#[test]
fn a_rotated_cube_has_no_ambiguous_voxels_away_from_its_edges() {
    // Half size 0.25: the rotated cube fits the normalized cube as it is.
    let (rot, half) = (DMat3::from_axis_angle(DVec3::new(1.0, 2.0, 3.0).normalize(), 0.7), 0.25);
    let cube = rotated_cube(rot, half);
    let grid = Grid::new(64).expect("grid");
    let active = ActiveVoxels::find(&cube, grid);
    let opts = DiagnosticOptions::default();
    let flags =
        ambiguity(&cube, &active, &MeshBvh::build(&cube), &Pseudonormals::new(&cube), &opts)
            .expect("flags");
    let stats = AmbiguityStats::of(64, &flags);
    for share in [stats.topo_c_share, stats.high_curv_share, stats.any_share] {
        assert!((0.0..=1.0).contains(&share), "{stats:?}");
    }
    // Away from the edges every probe (within h/√3 of an active voxel's centre, itself within
    // h√3/2 of its face) lands on the voxel's own face: one plane, one normal.
    let inv = rot.transpose();
    let h = grid.h();
    let (mut away, mut near_flagged) = (0, 0);
    for (key, f) in active.keys.iter().zip(&flags) {
        let q = (inv * grid.cell_center(unpack(*key))).abs();
        let axis = if q.x >= q.y && q.x >= q.z {
            0
        } else if q.y >= q.z {
            1
        } else {
            2
        };
        let edge_dist = (0..3).filter(|&b| b != axis).map(|b| half - q[b]).fold(f64::MAX, f64::min);
        if edge_dist > EDGE_BAND_VOXELS * h {
            away += 1;
            assert!(!f.any(), "voxel {:?} {edge_dist} from an edge is flagged {f:?}", unpack(*key));
        } else if f.any() {
            near_flagged += 1;
        }
    }
    println!("rotated cube at 64: {stats:?}; {away} voxels away from the edges");
    assert!(away > 1000, "only {away} voxels away from the edges");
    // The edges fold the surface by 90°: the test sees flags where there should be some.
    assert!(near_flagged > 0 && stats.topo_c > 0, "{stats:?}");
}
