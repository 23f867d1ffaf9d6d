//! Every shared mesh loads, or fails with a clear error.

use p2v_core::io;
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

/// Every file of the corpus (real files that exporters wrote, odd ones included) either loads
/// and cleans or fails with a one-line error; none panics the readers.
#[test]
fn every_corpus_file_loads_or_fails_with_a_one_line_error() {
    let mut names: Vec<String> = std::fs::read_dir(corpus_dir())
        .expect("corpus dir")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n != "MANIFEST.md" && n != "LICENSE")
        .collect();
    names.sort();
    assert_eq!(names.len(), 99, "expected the corpus's 99 files, found {}", names.len());
    let mut loaded = 0;
    for name in &names {
        let path = corpus_dir().join(name);
        let outcome = std::panic::catch_unwind(|| io::read_mesh(&path).and_then(|m| m.clean()));
        match outcome {
            Ok(Ok(_)) => loaded += 1,
            Ok(Err(e)) => {
                let message = e.to_string();
                assert!(!message.is_empty() && !message.contains('\n'), "{name}: {message:?}");
            }
            Err(_) => panic!("{name}: the reader panicked"),
        }
    }
    println!("{loaded} of {} corpus files load", names.len());
}
