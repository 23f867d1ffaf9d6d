//! Every shared mesh loads, or fails with a clear error.

use std::collections::BTreeMap;

use p2v_core::encode::pivot::SignMode;
use p2v_core::encode::policy::choose_sign;
use p2v_core::{CleanOptions, EncodeOptions, ErrorKind, io};
use p2v_tests::{WATERTIGHT, corpus_dir, meshes_dir};

#[test]
fn every_shared_mesh_loads_and_the_watertight_ones_are_closed() {
    let mut names: Vec<String> = std::fs::read_dir(meshes_dir())
        .expect("meshes dir")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !n.ends_with(".md") && !n.ends_with(".json"))
        .collect();
    names.sort();
    assert!(names.len() >= 15, "expected the 15 shared meshes, found {names:?}");
    for name in &names {
        let raw = io::read_mesh(&meshes_dir().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        let (mesh, _) = raw.clean().unwrap_or_else(|e| panic!("{name}: {e}"));
        let closed = mesh.topology().is_watertight();
        assert_eq!(closed, WATERTIGHT.contains(&name.as_str()), "{name}: watertight = {closed}");
    }
}

/// One row of the corpus MANIFEST: what trimesh reads in the file.
enum Row {
    /// Triangles as loaded, and whether the welded mesh is closed.
    Mesh { triangles: usize, closed: bool },
    /// The file holds no triangles.
    NoFaces,
}

/// The rows of `tests/data/corpus/MANIFEST.md`, by file name.
fn manifest() -> BTreeMap<String, Row> {
    let text = std::fs::read_to_string(corpus_dir().join("MANIFEST.md")).expect("MANIFEST.md");
    let mut rows = BTreeMap::new();
    for line in text.lines().filter(|l| l.starts_with("| ") && !l.starts_with("| file")) {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let row = match cells[3] {
            "no faces" => Row::NoFaces,
            n => Row::Mesh {
                triangles: n.parse().unwrap_or_else(|_| panic!("triangles in {line}")),
                closed: cells[4] == "yes",
            },
        };
        rows.insert(cells[1].to_string(), row);
    }
    rows
}

/// Why each file of the corpus without faces holds none, as its error must say: nothing at all,
/// vertices only, or lines (and points) only.
const NO_FACES: [(&str, &str); 20] = [
    ("empty.obj", "(empty)"),
    ("empty.ply", "(empty)"),
    ("empty.stl", "(empty)"),
    ("empty_nodes.glb", "(empty)"),
    ("face_in_group_name.obj", "(points only)"),
    ("obj_empty.obj", "(empty)"),
    ("obj_points.obj", "(points only)"),
    ("obj_wireframe.obj", "(lines only)"),
    ("ply_empty_ascii.ply", "(empty)"),
    ("ply_empty_bin.ply", "(empty)"),
    ("ply_empty_header.ply", "(empty)"),
    ("ply_points_ascii.ply", "(points only)"),
    ("ply_points_bin.ply", "(points only)"),
    ("points_ascii.ply", "(points only)"),
    ("points_ascii_with_lists.ply", "(points only)"),
    ("points_bin.ply", "(points only)"),
    ("points_emptyascii.ply", "(points only)"),
    ("points_emptyface.ply", "(points only)"),
    ("stl_empty_ascii.stl", "(empty)"),
    ("stl_empty_bin.stl", "(empty)"),
];

/// Every file of the corpus (real files that exporters wrote, odd ones included) loads with
/// the triangles its MANIFEST row counts and is closed after welding where the row says so, or, where the row says it has no faces, fails with a
/// one-line error that says why (empty, points only, lines only); none panics the readers.
#[test]
fn every_corpus_file_loads_as_its_manifest_says() {
    let rows = manifest();
    assert_eq!(rows.len(), 99, "expected the corpus's 99 MANIFEST rows, found {}", rows.len());
    let mut loaded = 0;
    for (name, row) in &rows {
        let path = corpus_dir().join(name);
        let outcome = std::panic::catch_unwind(|| {
            io::read_mesh(&path).and_then(|raw| Ok((raw.triangles.len(), raw.clean()?)))
        });
        let Ok(outcome) = outcome else { panic!("{name}: the reader panicked") };
        match (row, outcome) {
            (Row::Mesh { triangles, closed }, Ok((read, (mesh, _)))) => {
                assert_eq!(read, *triangles, "{name}: triangles read");
                // trimesh keeps capsule.obj's 200 repeated triangles, which make its edges
                // non-manifold; clean drops them and the capsule is closed.
                let closed = *closed || name == "capsule.obj";
                assert_eq!(mesh.topology().is_watertight(), closed, "{name}: closed");
                loaded += 1;
            }
            (Row::Mesh { .. }, Err(e)) => panic!("{name}: has faces but fails: {e}"),
            (Row::NoFaces, Ok(_)) => panic!("{name}: has no faces but loads"),
            (Row::NoFaces, Err(e)) => {
                let message = e.to_string();
                assert!(!message.contains('\n'), "{name}: one line: {message:?}");
                let why = NO_FACES.iter().find(|(n, _)| n == name).map(|(_, why)| *why);
                let why = why.unwrap_or_else(|| panic!("{name}: not in NO_FACES"));
                assert!(message.contains("no faces") && message.contains(why), "{name}: {message}");
                assert!(
                    matches!(e.kind(), ErrorKind::InvalidMesh | ErrorKind::Unsupported),
                    "{name}: {:?}",
                    e.kind()
                );
            }
        }
    }
    assert_eq!(loaded, 79, "files with faces that load");
}

/// Issue 15: CAD parts whose copies of a corner differ by float noise are closed once the noise
/// is welded (the default tolerance), so the encoder takes the exact pseudonormal sign path
/// instead of winding numbers.
#[test]
fn issue_15_float_noise_cad_parts_close_and_take_pseudonormal_signs() {
    for (name, exact_vertices, welded_vertices) in [
        ("angle_block.STL", 398, 352),
        ("idler_riser.STL", 803, 782),
        ("octagonal_pocket.stl", 1658, 1631),
    ] {
        let raw = io::read_mesh(&corpus_dir().join(name)).expect(name);
        let (exact, _) = raw.clone().clean_with(&CleanOptions::EXACT).expect(name);
        assert_eq!(exact.positions.len(), exact_vertices, "{name}");
        assert!(!exact.topology().is_watertight(), "{name}: open without the tolerance");
        let (mesh, report) = raw.clean().expect(name);
        assert_eq!(mesh.positions.len(), welded_vertices, "{name}");
        assert_eq!(report.welded_near_vertices, exact_vertices - welded_vertices, "{name}");
        let topo = mesh.topology();
        assert!(topo.is_watertight() && topo.misoriented_edges == 0, "{name}: {topo:?}");
        assert_eq!(report.topology, topo, "{name}: the report's topology is the clean mesh's");
        let mut opts = EncodeOptions::default();
        assert_eq!(choose_sign(&report.topology, &mut opts), None, "{name}: pseudonormal signs");
        assert_eq!(opts.pivot.sign, SignMode::Pseudonormal, "{name}");
    }
}
