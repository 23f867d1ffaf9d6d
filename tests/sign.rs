//! The two sign modes: the fast winding number agrees with the pseudonormal on the watertight
//! meshes, and gives the right inside/outside where the pseudonormal cannot (a mesh with a
//! hole); a holed mesh encoded with winding signs decodes closed.

use p2v_core::TriMesh;
use p2v_core::decode::field::{CrackRule, FieldOptions};
use p2v_core::encode::pivot::{PivotOptions, SignMode};
use p2v_core::encode::sign::Pseudonormals;
use p2v_core::eval::metrics::sample_surface;
use p2v_core::geom::closest::MeshBvh;
use p2v_core::geom::normalize::Normalization;
use p2v_core::geom::winding::{WindingNumber, WindingTree};
use p2v_core::glam::Vec3;
use p2v_core::repair::watertight::WatertightOptions;
use p2v_core::{
    DecodeOptions, EncodeOptions, Preset, Stages, decode::decode_with, encode::encode_with,
};
use p2v_tests::{WATERTIGHT, load};
use rayon::prelude::*;

/// Queries closer to the surface than this (normalized units, 1/20 of a voxel at 1024) are
/// left out: there both signs are decided by f32 rounding.
const SURFACE_GAP: f32 = 5e-5;
/// Random queries per mesh: half uniform in the cube, half near the surface.
const QUERIES: usize = 20_000;
/// At most one query in this many may get different signs, and only where the exact winding
/// number sides with the fast one: watertight meshes can still fold (Duck.glb has a folded
/// sliver whose two faces point almost opposite ways, so the pseudonormal of their shared edge
/// points nowhere; 1 query in 20,000 lands there). Everywhere else the signs must agree.
const FOLD_SHARE: usize = 5_000;
/// Error allowed on an exact winding number (sums of a few f64 solid angles).
const WINDING_TOL: f64 = 1e-9;

/// Uniform points in the normalized cube and surface samples pushed off the surface by up to
/// two voxels at 256, deterministic.
fn queries(unit: &TriMesh, n: usize, seed: u64) -> Vec<Vec3> {
    let near = sample_surface(unit, n / 2, seed).expect("samples");
    let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let mut next = move || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((state >> 40) as f32) / ((1u64 << 24) as f32) - 0.5
    };
    let mut out: Vec<Vec3> = (0..n / 2).map(|_| Vec3::new(next(), next(), next())).collect();
    out.extend(near.iter().map(|&p| p + Vec3::new(next(), next(), next()) * (4.0 / 256.0)));
    out
}

/// The pseudonormal sign is exact on closed, oriented, unfolded meshes, so the two agree there;
/// where they do not, the winding number must be the right one.
#[test]
fn winding_sign_equals_pseudonormal_sign_on_watertight_meshes() {
    let rows: Vec<(&str, usize, usize, usize)> = WATERTIGHT
        .par_iter()
        .map(|&name| {
            let mesh = load(name);
            let unit = Normalization::fit(&mesh, 1.0 / 64.0).expect("fit").apply(&mesh);
            let bvh = MeshBvh::build(&unit);
            let normals = Pseudonormals::new(&unit);
            let tree = WindingTree::build(&unit);
            let qs = queries(&unit, QUERIES, 17);
            let (mut compared, mut disagree, mut wrong_winding) = (0, 0, 0);
            for q in qs {
                let hit = bvh.closest(q, f32::INFINITY).expect("hit");
                if hit.dist_sq.sqrt() < SURFACE_GAP {
                    continue;
                }
                compared += 1;
                let pseudo_inside = normals.sign(q, &hit) < 0.0;
                let winding_inside = tree.is_inside(q);
                if pseudo_inside != winding_inside {
                    disagree += 1;
                    // Then the fast winding number must be the one that is right.
                    let exact = exact_winding_number(&unit, q);
                    if (exact >= 0.5) != winding_inside {
                        wrong_winding += 1;
                    }
                }
            }
            (name, compared, disagree, wrong_winding)
        })
        .collect();
    for (name, compared, disagree, wrong) in &rows {
        println!(
            "{name:<16} {compared} queries, {disagree} disagree, {wrong} with the winding wrong"
        );
        assert!(*compared > QUERIES * 9 / 10, "{name}: only {compared} queries compared");
        assert_eq!(*wrong, 0, "{name}: the fast winding number disagrees with the exact one");
        assert!(*disagree <= compared / FOLD_SHARE, "{name}: {disagree} of {compared} disagree");
    }
}

/// The winding number of `q` summed over every triangle (van Oosterom & Strackee), the
/// reference for [`WindingTree`].
fn exact_winding_number(mesh: &TriMesh, q: Vec3) -> f64 {
    let sum: f64 = (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, c] = mesh.corners(t).map(|p| (p - q).as_dvec3());
            let (la, lb, lc) = (a.length(), b.length(), c.length());
            let den = la * lb * lc + a.dot(b) * lc + b.dot(c) * la + c.dot(a) * lb;
            2.0 * a.dot(b.cross(c)).atan2(den)
        })
        .sum();
    sum / (4.0 * std::f64::consts::PI)
}

/// The cube `[-1, 1]³` as 12 outward triangles without its top face (z = 1).
fn open_box() -> TriMesh {
    let positions: Vec<Vec3> = (0..8)
        .map(|i| {
            Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32) * 2.0 - 1.0
        })
        .collect();
    let quads = [[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1]];
    let triangles = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
    TriMesh::new(positions, triangles).expect("open box")
}

#[test]
fn winding_number_tells_inside_from_outside_on_a_box_with_a_hole() {
    let mesh = open_box();
    let tree = WindingTree::build(&mesh);
    // Each face of a cube subtends a sixth of the sphere from its centre: five faces give 5/6.
    let centre = tree.winding_number(Vec3::ZERO);
    assert!((centre - 5.0 / 6.0).abs() < WINDING_TOL, "w(centre) = {centre}");
    assert!(tree.is_inside(Vec3::ZERO));
    // One unit above the hole the missing face would subtend a sixth too, from its front side.
    let above = tree.winding_number(Vec3::new(0.0, 0.0, 2.0));
    assert!((above - 1.0 / 6.0).abs() < WINDING_TOL, "w(above) = {above}");
    assert!(!tree.is_inside(Vec3::new(0.0, 0.0, 2.0)));
    // Below the closed bottom, beside a wall: outside.
    for q in [Vec3::new(0.0, 0.0, -1.5), Vec3::new(1.5, 0.2, 0.0), Vec3::new(3.0, 3.0, 3.0)] {
        let w = tree.winding_number(q);
        assert!(w.abs() < 0.5 && !tree.is_inside(q), "w({q}) = {w}");
    }
    // Inside near the hole, w still says inside until about the hole's plane.
    assert!(tree.is_inside(Vec3::new(0.0, 0.0, 0.8)));
}

/// An open mesh with winding signs: the default decode is closed, and the box's inside, which
/// the hole joins to the outside, is outside, so nothing is left (an error); the sign fixes
/// and growth of `CrackRule::FixSigns` keep its walls (with the hole's rim open: no token
/// stands for the missing face). Converted first, it decodes closed around the walls.
#[test]
fn a_box_with_a_hole_decodes_on_its_walls_and_closed_once_converted() {
    let mesh = open_box();
    let res = 32;
    let opts = EncodeOptions {
        preset: Preset::Pivot { res },
        pivot: PivotOptions { sign: SignMode::Winding, ..PivotOptions::default() },
        ..EncodeOptions::default()
    };
    let encoded = encode_with(&mesh, &opts, None, &mut Stages::default()).expect("encode");
    assert_eq!(encoded.tokens.meta.pivot.sign, SignMode::Winding);
    // Every token's sign is the winding number's at its voxel centre.
    let unit = encoded.tokens.meta.normalization.apply(&mesh);
    let tree = WindingTree::build(&unit);
    let grid = p2v_core::geom::grid::Grid::new(res).expect("grid");
    for (p, &s) in encoded.tokens.pivots.iter().zip(&encoded.tokens.signs) {
        let c = grid.cell_center(grid.cell_of(*p)).as_vec3();
        assert_eq!(s == -1, tree.is_inside(c), "voxel at {c}");
    }
    let empty = decode_with(&encoded.tokens, &DecodeOptions::default(), &mut Stages::default());
    assert!(empty.is_err(), "an open box decodes to {:?}", empty.map(|d| d.mesh.topology()));
    let fix_signs = DecodeOptions {
        field: FieldOptions { cracks: CrackRule::FixSigns, ..FieldOptions::default() },
        ..DecodeOptions::default()
    };
    let decoded = decode_with(&encoded.tokens, &fix_signs, &mut Stages::default()).expect("decode");
    println!("open box at {res}, winding signs: {:?}", decoded.mesh.topology());
    let voxel = 1.0 / (f64::from(res) * encoded.tokens.meta.normalization.scale);
    let bvh = MeshBvh::build(&mesh);
    let worst = decoded
        .mesh
        .positions
        .iter()
        .map(|&p| f64::from(bvh.closest(p, f32::INFINITY).expect("hit").dist_sq).sqrt())
        .fold(0.0, f64::max);
    assert!(worst < 2.0 * voxel, "a vertex is {worst} from the box (voxel {voxel})");

    let converted = EncodeOptions {
        watertight: Some(WatertightOptions { res: 64, ..WatertightOptions::default() }),
        ..opts
    };
    let encoded = encode_with(&mesh, &converted, None, &mut Stages::default()).expect("encode");
    let decoded = decode_with(&encoded.tokens, &DecodeOptions::default(), &mut Stages::default())
        .expect("decode");
    let topo = decoded.mesh.topology();
    assert!(topo.is_watertight() && topo.components == 1, "{topo:?}");
    // A closed cup around the walls: some volume, far less than the filled box's 8.
    let volume = decoded.mesh.signed_volume();
    assert!(volume > 0.1 && volume < 4.0, "volume {volume}");
}
