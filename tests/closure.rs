//! Closure by construction (SPEC §3): every closed file of `tests/data` (the watertight meshes
//! and the corpus's files marked closed) decodes closed, manifold and oriented at pivot-128 and
//! pivot-256, and so does a rotated plate with through-holes 1 to 3 voxels thick. A closed file
//! whose triangles are not consistently oriented (the corpus's `multibody.stl`: two copies of
//! a box, one inside out, that cleaning merges) has no inside for the signs to find: its tokens
//! label every region outside and decode to nothing, so it is encoded as the CLI advises, after
//! the watertight conversion.

use std::path::PathBuf;

use p2v_core::eval::grid_sdf::grid_sdf_mesh;
use p2v_core::geom::active::ActiveVoxels;
use p2v_core::geom::closest::MeshBvh;
use p2v_core::geom::grid::Grid;
use p2v_core::geom::normalize::Normalization;
use p2v_core::geom::winding::WindingTree;
use p2v_core::glam::{Quat, Vec3};
use p2v_core::repair::watertight::WatertightOptions;
use p2v_core::{
    DecodeOptions, EncodeOptions, Preset, Stages, Topology, TriMesh, decode::decode_with,
    encode::encode_with, io,
};
use p2v_tests::{WATERTIGHT, corpus_dir, meshes_dir, p2s};
use rayon::prelude::*;

/// The closed files: the watertight meshes and the corpus rows of MANIFEST.md marked closed.
fn closed_files() -> Vec<PathBuf> {
    let manifest =
        std::fs::read_to_string(corpus_dir().join("MANIFEST.md")).expect("corpus manifest");
    let corpus = manifest.lines().filter_map(|line| {
        let cols: Vec<&str> = line.split('|').map(str::trim).collect();
        (cols.len() > 4 && cols[4] == "yes").then(|| corpus_dir().join(cols[1]))
    });
    let mut files: Vec<PathBuf> = WATERTIGHT.iter().map(|n| meshes_dir().join(n)).collect();
    files.extend(corpus);
    files
}

/// Boundary, non-manifold and misoriented edges.
fn open_edges(t: &Topology) -> (usize, usize, usize) {
    (t.boundary_edges, t.non_manifold_edges, t.misoriented_edges)
}

/// Encodes `mesh` with pivot-`res` (after the watertight conversion when its triangles are not
/// consistently oriented) and decodes it (normalized frame) with the default options.
fn round_trip(mesh: &TriMesh, res: u32) -> p2v_core::Result<p2v_core::Decoded> {
    let watertight =
        (mesh.topology().misoriented_edges > 0).then(|| WatertightOptions::for_levels(&[res]));
    let opts =
        EncodeOptions { preset: Preset::Pivot { res }, watertight, ..EncodeOptions::default() };
    let encoded = encode_with(mesh, &opts, None, &mut Stages::default())?;
    let dopts = DecodeOptions { normalized: true, ..DecodeOptions::default() };
    decode_with(&encoded.tokens, &dopts, &mut Stages::default())
}

#[test]
fn every_closed_file_decodes_closed_at_128_and_256() {
    let files = closed_files();
    assert!(files.len() > 50, "only {} closed files", files.len());
    for res in [128, 256] {
        let rows: Vec<(String, String, usize)> = files
            .par_iter()
            .map(|path| {
                let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
                let name = name.unwrap_or_default();
                let raw = io::read_mesh(path).unwrap_or_else(|e| panic!("{name}: {e}"));
                let mesh = raw.clean().unwrap_or_else(|e| panic!("{name}: {e}")).0;
                match round_trip(&mesh, res) {
                    Ok(d) => (
                        name,
                        format!("{:?}", open_edges(&d.mesh.topology())),
                        d.field.conflict_vertices,
                    ),
                    Err(e) => (name, e.to_string(), 0),
                }
            })
            .collect();
        println!(
            "pivot-{res}: file, (boundary, non-manifold, misoriented) edges, conflict vertices"
        );
        for (name, open, conflicts) in &rows {
            println!("  {name:<32} {open} {conflicts}");
        }
        let failures: Vec<&(String, String, usize)> =
            rows.iter().filter(|r| r.1 != "(0, 0, 0)").collect();
        assert!(failures.is_empty(), "pivot-{res}: {failures:#?}");
    }
}

/// A square plate, 5 × 5 unit squares with 4 square through-holes, `thickness` thick, as a
/// closed mesh, turned off the axes by `rotation`.
fn holed_plate(thickness: f32, rotation: Quat) -> TriMesh {
    const N: i32 = 5;
    let present =
        |a: i32, b: i32| (0..N).contains(&a) && (0..N).contains(&b) && !(a % 2 == 1 && b % 2 == 1);
    let mut positions: Vec<Vec3> = Vec::new();
    let mut index = std::collections::HashMap::new();
    let mut vertex = |x: i32, y: i32, z: i32| -> u32 {
        *index.entry((x, y, z)).or_insert_with(|| {
            let p = Vec3::new(x as f32 / N as f32, y as f32 / N as f32, z as f32 * thickness);
            positions.push(rotation * (p - Vec3::new(0.5, 0.5, 0.5 * thickness)));
            positions.len() as u32 - 1
        })
    };
    let mut triangles = Vec::new();
    // A quad by its corners in order around `normal`, wound to face it.
    let mut quad =
        |c: [(i32, i32, i32); 4], normal: Vec3, vertex: &mut dyn FnMut(i32, i32, i32) -> u32| {
            let p = c.map(|(x, y, z)| Vec3::new(x as f32, y as f32, z as f32));
            let v = c.map(|(x, y, z)| vertex(x, y, z));
            let (a, b, d) = if (p[1] - p[0]).cross(p[2] - p[0]).dot(normal) > 0.0 {
                (v[1], v[2], v[3])
            } else {
                (v[3], v[2], v[1])
            };
            triangles.push([v[0], a, b]);
            triangles.push([v[0], b, d]);
        };
    for a in 0..N {
        for b in 0..N {
            if !present(a, b) {
                continue;
            }
            for z in [0, 1] {
                let n = Vec3::Z * if z == 1 { 1.0 } else { -1.0 };
                quad([(a, b, z), (a + 1, b, z), (a + 1, b + 1, z), (a, b + 1, z)], n, &mut vertex);
            }
            if !present(a - 1, b) {
                quad([(a, b, 0), (a, b + 1, 0), (a, b + 1, 1), (a, b, 1)], -Vec3::X, &mut vertex);
            }
            if !present(a + 1, b) {
                let x = a + 1;
                quad([(x, b, 0), (x, b + 1, 0), (x, b + 1, 1), (x, b, 1)], Vec3::X, &mut vertex);
            }
            if !present(a, b - 1) {
                quad([(a, b, 0), (a + 1, b, 0), (a + 1, b, 1), (a, b, 1)], -Vec3::Y, &mut vertex);
            }
            if !present(a, b + 1) {
                let y = b + 1;
                quad([(a, y, 0), (a + 1, y, 0), (a + 1, y, 1), (a, y, 1)], Vec3::Y, &mut vertex);
            }
        }
    }
    TriMesh { positions, triangles }
}

#[test]
fn a_rotated_holed_plate_one_to_three_voxels_thick_decodes_closed() {
    const RES: u32 = 128;
    let rotation = Quat::from_axis_angle(Vec3::new(1.0, 2.0, 0.5).normalize(), 0.4);
    let margin = EncodeOptions::default().margin;
    println!(
        "plate at pivot-{RES}: voxels thick, (boundary, non-manifold, misoriented) edges, components, p2s x1e3 pivot | exact SDF"
    );
    let mut failures = Vec::new();
    for voxels in [1.0f32, 1.5, 2.0, 3.0] {
        // The thickness in the normalized frame, where the plate's extent sets the scale.
        let mut thickness = voxels / RES as f32;
        for _ in 0..3 {
            let scale = Normalization::fit(&holed_plate(thickness, rotation), margin)
                .expect("fit")
                .scale as f32;
            thickness = voxels / RES as f32 / scale;
        }
        let plate = holed_plate(thickness, rotation);
        assert_eq!(open_edges(&plate.topology()), (0, 0, 0), "the plate is closed");
        let decoded = round_trip(&plate, RES).expect("decode");
        let unit = Normalization::fit(&plate, margin).expect("fit").apply(&plate);
        let active = ActiveVoxels::find(&unit, Grid::new(RES).expect("grid"));
        let sdf = grid_sdf_mesh(&active, &MeshBvh::build(&unit), &WindingTree::build(&unit));
        let topology = decoded.mesh.topology();
        println!(
            "  {voxels:.1} {:?} {} {:.4} | {:.4}",
            open_edges(&topology),
            topology.components,
            p2s(&unit, &decoded.mesh, 20_000) * 1e3,
            p2s(&unit, &sdf, 20_000) * 1e3
        );
        if open_edges(&topology) != (0, 0, 0) {
            failures.push(format!("{voxels} voxels: {:?}", open_edges(&topology)));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// An outward box `[lo, hi]` turned by `rotation` about the origin, as 12 triangles appended
/// to `mesh`.
fn push_box(mesh: &mut TriMesh, lo: Vec3, hi: Vec3, rotation: Quat) {
    let first = mesh.positions.len() as u32;
    for i in 0..8 {
        let pick = |bit: u32, a: f32, b: f32| if i & bit == 0 { a } else { b };
        let p = Vec3::new(pick(1, lo.x, hi.x), pick(2, lo.y, hi.y), pick(4, lo.z, hi.z));
        mesh.positions.push(rotation * p);
    }
    let quads =
        [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
    for q in quads.map(|q| q.map(|i| i + first)) {
        mesh.triangles.push([q[0], q[1], q[2]]);
        mesh.triangles.push([q[0], q[2], q[3]]);
    }
}

#[test]
fn overlapping_and_nested_bodies_decode_as_their_union() {
    const RES: u32 = 64;
    let rotation = Quat::from_axis_angle(Vec3::new(1.0, 2.0, 0.5).normalize(), 0.4);
    let mut mesh = TriMesh { positions: Vec::new(), triangles: Vec::new() };
    // Two unit boxes overlapping in a half-unit cube, and a small box inside the first.
    push_box(&mut mesh, Vec3::ZERO, Vec3::ONE, rotation);
    push_box(&mut mesh, Vec3::splat(0.5), Vec3::splat(1.5), rotation);
    push_box(&mut mesh, Vec3::splat(0.1), Vec3::splat(0.3), rotation);
    assert_eq!(open_edges(&mesh.topology()), (0, 0, 0), "three closed boxes");
    let union_volume = 2.0 - 0.125;
    let opts = EncodeOptions { preset: Preset::Pivot { res: RES }, ..EncodeOptions::default() };
    let encoded = encode_with(&mesh, &opts, None, &mut Stages::default()).expect("encode");
    assert!(encoded.pivot_stats.internal_dropped > 0, "the inner walls are dropped");
    let decoded = decode_with(&encoded.tokens, &DecodeOptions::default(), &mut Stages::default())
        .expect("decode");
    let topology = decoded.mesh.topology();
    assert_eq!(open_edges(&topology), (0, 0, 0));
    // One sphere-like surface: no inner walls, no inner box.
    assert_eq!((topology.components, topology.euler), (1, 2), "{topology:?}");
    let volume = decoded.mesh.signed_volume();
    assert!((volume / union_volume - 1.0).abs() < 0.03, "volume {volume} vs {union_volume}");
}

/// A tube of radius `r` along the figure-eight curve `(sin t, sin t cos t, 0)`, turned by
/// `rotation`: one closed, outward part that passes through itself where the curve crosses
/// (at the origin, at right angles), so that each branch's wall inside the other is inner
/// surface.
fn figure_eight_tube(r: f32, along: u32, around: u32, rotation: Quat) -> TriMesh {
    let mut positions = Vec::new();
    for i in 0..along {
        let t = std::f32::consts::TAU * i as f32 / along as f32;
        let c = Vec3::new(t.sin(), t.sin() * t.cos(), 0.0);
        let tangent = Vec3::new(t.cos(), (2.0 * t).cos(), 0.0).normalize();
        let normal = Vec3::Z.cross(tangent);
        for j in 0..around {
            let v = std::f32::consts::TAU * j as f32 / around as f32;
            positions.push(rotation * (c + r * (v.cos() * normal + v.sin() * Vec3::Z)));
        }
    }
    let at = |i: u32, j: u32| (i % along) * around + j % around;
    let mut triangles = Vec::new();
    for i in 0..along {
        for j in 0..around {
            let [a, b, c, d] = [at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1)];
            triangles.push([a, b, c]);
            triangles.push([a, c, d]);
        }
    }
    let mut mesh = TriMesh { positions, triangles };
    if mesh.signed_volume() < 0.0 {
        mesh.triangles.iter_mut().for_each(|t| t.swap(1, 2));
    }
    mesh
}

#[test]
fn a_part_crossing_itself_decodes_as_its_union() {
    let r = 0.12f32;
    let rotation = Quat::from_axis_angle(Vec3::new(1.0, 2.0, 0.5).normalize(), 0.4);
    let mesh = figure_eight_tube(r, 400, 48, rotation);
    let topology = mesh.topology();
    assert_eq!(open_edges(&topology), (0, 0, 0), "the tube is closed");
    assert_eq!(topology.components, 1, "one part");
    // The tube's volume counts the crossing's Steinmetz solid (16 r³ / 3) twice.
    let length: f64 = (0..100_000)
        .map(|k| {
            let t = std::f64::consts::TAU * (k as f64 + 0.5) / 100_000.0;
            (t.cos().powi(2) + (2.0 * t).cos().powi(2)).sqrt() * std::f64::consts::TAU / 100_000.0
        })
        .sum();
    let r = f64::from(r);
    let scale = Normalization::fit(&mesh, EncodeOptions::default().margin).expect("fit").scale;
    let union_volume =
        (std::f64::consts::PI * r * r * length - 16.0 * r.powi(3) / 3.0) * scale.powi(3);
    for name in ["pivot-128", "pivot-256", "pyramid-512"] {
        let preset: Preset = name.parse().expect("preset");
        let opts = EncodeOptions { preset, ..EncodeOptions::default() };
        let encoded = encode_with(&mesh, &opts, None, &mut Stages::default()).expect("encode");
        let dopts = DecodeOptions { normalized: true, ..DecodeOptions::default() };
        let decoded = decode_with(&encoded.tokens, &dopts, &mut Stages::default()).expect("decode");
        let topology = decoded.mesh.topology();
        let volume = decoded.mesh.signed_volume();
        println!(
            "{name}: dropped {}, flipped {}, {topology:?}, volume {volume:.5} vs {union_volume:.5}",
            encoded.pivot_stats.internal_dropped, encoded.pivot_stats.signs_flipped
        );
        assert_eq!(open_edges(&topology), (0, 0, 0));
        // Two loops joined where they cross: one surface of genus 2, no inner walls.
        assert_eq!((topology.components, topology.euler), (1, -2), "{name}: {topology:?}");
        assert!((volume / union_volume - 1.0).abs() < 0.02, "{name}: volume {volume}");
    }
}
