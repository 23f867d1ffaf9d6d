//! Shared helpers of the integration tests: where the real meshes are, loading them, and exact
//! point-to-surface distances.

use std::path::PathBuf;

use p2v_core::closest::MeshBvh;
use p2v_core::metrics::sample_surface;
use p2v_core::{TriMesh, io};

/// The watertight meshes of `shared/meshes` (its MANIFEST).
pub const WATERTIGHT: [&str; 6] =
    ["spot.obj", "fandisk.obj", "rocker-arm.obj", "Duck.glb", "ADIS16480.STL", "igea.ply"];

/// The folder of real test meshes: `$P2V_MESHES`, else `shared/meshes` beside the checkout.
pub fn meshes_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("P2V_MESHES") {
        return PathBuf::from(dir);
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    root.ancestors()
        .map(|a| a.join("shared/meshes"))
        .find(|p| p.is_dir())
        .unwrap_or_else(|| panic!("no shared/meshes above {}; set P2V_MESHES", root.display()))
}

/// Loads and cleans `name` from [`meshes_dir`].
pub fn load(name: &str) -> TriMesh {
    let path = meshes_dir().join(name);
    let raw = io::read_mesh(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
    raw.clean().unwrap_or_else(|e| panic!("{name}: {e}")).0
}

/// Exact point-to-surface distances between two meshes (same frame), both directions.
#[derive(Debug, Clone, Copy)]
pub struct P2s {
    /// Mean distance of samples of `a` to the surface of `b`, and of `b` to `a`, averaged.
    pub mean: f64,
    /// Largest distance in either direction.
    pub max: f64,
}

/// [`P2s`] with `n` samples per side and a fixed seed.
pub fn p2s(a: &TriMesh, b: &TriMesh, n: usize) -> P2s {
    let one_way = |from: &TriMesh, to: &TriMesh| {
        let bvh = MeshBvh::build(to);
        let samples = sample_surface(from, n, 7).expect("samples");
        let d: Vec<f64> = bvh
            .closest_many(&samples, f32::INFINITY)
            .iter()
            .map(|h| h.map_or(f64::INFINITY, |h| f64::from(h.dist_sq).sqrt()))
            .collect();
        (d.iter().sum::<f64>() / d.len() as f64, d.iter().copied().fold(0.0, f64::max))
    };
    let (m1, x1) = one_way(a, b);
    let (m2, x2) = one_way(b, a);
    P2s { mean: 0.5 * (m1 + m2), max: x1.max(x2) }
}
