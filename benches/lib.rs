//! What the benchmarks share: which mesh they run on.

/// The shared mesh to bench: `$P2V_BENCH_MESH`, default `igea.ply` (268k triangles, the
/// issue's speed target).
pub fn mesh_name() -> String {
    std::env::var("P2V_BENCH_MESH").unwrap_or_else(|_| "igea.ply".into())
}
