//! Shared helpers of the integration tests: where the real meshes are, loading them, and exact
//! point-to-surface distances.

use std::path::{Path, PathBuf};

use p2v_core::eval::metrics::{p2s_to_mesh, sample_surface};
use p2v_core::geom::closest::MeshBvh;
use p2v_core::{TriMesh, io};

/// The watertight meshes of `tests/data/meshes` (its MANIFEST).
pub const WATERTIGHT: [&str; 6] =
    ["spot.obj", "fandisk.obj", "rocker-arm.obj", "Duck.glb", "ADIS16480.STL", "igea.ply"];

/// The folder of real test meshes: `$P2V_MESHES`, else the repository's `tests/data/meshes`.
pub fn meshes_dir() -> PathBuf {
    std::env::var_os("P2V_MESHES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/meshes"))
}

/// The folder of the corpus of real files (`tests/data/corpus`, its MANIFEST.md).
pub fn corpus_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/corpus")
}

/// Loads and cleans `name` from [`meshes_dir`].
pub fn load(name: &str) -> TriMesh {
    load_path(&meshes_dir().join(name))
}

/// Loads the mesh at `path` and cleans it, as the CLI does.
pub fn load_path(path: &Path) -> TriMesh {
    let raw = io::read_mesh(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    raw.clean().unwrap_or_else(|e| panic!("{}: {e}", path.display())).0
}

/// Mean exact point-to-surface distance between two meshes (same frame), the average of both
/// directions, with `n` samples per side and a fixed seed.
pub fn p2s(a: &TriMesh, b: &TriMesh, n: usize) -> f64 {
    let one_way = |from: &TriMesh, to: &TriMesh| {
        let samples = sample_surface(from, n, 7).expect("samples");
        p2s_to_mesh(&samples, &MeshBvh::build(to)).expect("p2s").mean
    };
    0.5 * (one_way(a, b) + one_way(b, a))
}
