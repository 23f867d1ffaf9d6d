//! Every shared mesh loads, or fails with a clear error.

use p2v_core::io;
use p2v_tests::{WATERTIGHT, meshes_dir};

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
