//! Discrete mean curvature per vertex, for the paper's pyramid score (SPEC §4).
//!
//! Input: a mesh in any frame; output: `|H|` per vertex in inverse units of that frame. The
//! estimator is the cotangent Laplace–Beltrami operator of Meyer, Desbrun, Schröder & Barr
//! ("Discrete differential-geometry operators for triangulated 2-manifolds", 2003):
//! `Δx_i = 1/(2 A_i) Σ_j (cot α_ij + cot β_ij)(x_j − x_i) = 2 H_i n_i`, with their mixed area
//! `A_i`: the Voronoi area of the vertex in each non-obtuse triangle, and half or a quarter of
//! an obtuse triangle's area (half at the obtuse corner). Triangles of near-zero area
//! contribute nothing (their cotangents are undefined), and so do vertices without area
//! (`|H| = 0`).
//!
//! Samples read the curvature at their point by barycentric interpolation of the vertex values
//! ([`sample_curvature`]). Cost `O(V + T)`.

use glam::{DVec3, Vec3};

use crate::geom::mesh::TriMesh;

/// Triangles whose doubled area is below this fraction of their longest squared edge are
/// treated as degenerate: their cotangents would be huge and meaningless.
const DEGENERATE: f64 = 1e-12;

/// `|H|` at every vertex of `mesh` (module docs), in inverse units of the mesh's frame.
pub fn vertex_mean_curvature(mesh: &TriMesh) -> Vec<f32> {
    let n = mesh.positions.len();
    let mut laplacian = vec![DVec3::ZERO; n];
    let mut area = vec![0.0f64; n];
    for tri in &mesh.triangles {
        let idx = tri.map(|i| i as usize);
        let x = idx.map(|i| mesh.positions[i].as_dvec3());
        let cross = (x[1] - x[0]).cross(x[2] - x[0]).length();
        let longest = (0..3).map(|k| (x[(k + 1) % 3] - x[k]).length_squared()).fold(0.0, f64::max);
        if cross.is_nan() || cross <= DEGENERATE * longest {
            continue;
        }
        let cot: [f64; 3] = std::array::from_fn(|k| {
            let (a, b) = ((k + 1) % 3, (k + 2) % 3);
            (x[a] - x[k]).dot(x[b] - x[k]) / cross
        });
        let obtuse = (0..3).find(|&k| cot[k] < 0.0);
        for k in 0..3 {
            // The angle at corner k faces the edge (k+1, k+2).
            let (a, b) = ((k + 1) % 3, (k + 2) % 3);
            laplacian[idx[a]] += cot[k] * (x[b] - x[a]);
            laplacian[idx[b]] += cot[k] * (x[a] - x[b]);
            area[idx[k]] += match obtuse {
                // Voronoi: (|x_k x_a|² cot b + |x_k x_b|² cot a) / 8.
                None => {
                    ((x[a] - x[k]).length_squared() * cot[b]
                        + (x[b] - x[k]).length_squared() * cot[a])
                        / 8.0
                }
                Some(o) if o == k => cross / 4.0,
                Some(_) => cross / 8.0,
            };
        }
    }
    // Σ_j (cot α + cot β)(x_j − x_i) was accumulated as Σ over the two corners facing each
    // edge; Δx = that / (2A), |H| = |Δx| / 2.
    laplacian
        .iter()
        .zip(&area)
        .map(|(l, &a)| if a > 0.0 { (l.length() / (4.0 * a)) as f32 } else { 0.0 })
        .collect()
}

/// The curvature at point `p` of triangle `t` of `mesh`: the vertex values `curvature`
/// ([`vertex_mean_curvature`]) interpolated barycentrically.
pub fn sample_curvature(mesh: &TriMesh, curvature: &[f32], t: u32, p: Vec3) -> f32 {
    let tri = mesh.triangles[t as usize];
    let [a, b, c] = mesh.corners(t as usize).map(Vec3::as_dvec3);
    let (v0, v1, v2) = (b - a, c - a, p.as_dvec3() - a);
    let (d00, d01, d11) = (v0.dot(v0), v0.dot(v1), v1.dot(v1));
    let (d20, d21) = (v2.dot(v0), v2.dot(v1));
    let denom = d00 * d11 - d01 * d01;
    let k = tri.map(|i| f64::from(curvature[i as usize]));
    if denom.is_nan() || denom <= 0.0 {
        return ((k[0] + k[1] + k[2]) / 3.0) as f32;
    }
    let v = ((d11 * d20 - d01 * d21) / denom).clamp(0.0, 1.0);
    let w = ((d00 * d21 - d01 * d20) / denom).clamp(0.0, 1.0 - v);
    ((1.0 - v - w) * k[0] + v * k[1] + w * k[2]) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::closest::test_meshes::icosphere;

    /// The estimator on a subdivided icosahedron, whose triangles are nearly regular: within a
    /// few percent of the exact `1/r` (the flat facets bias it slightly).
    const SPHERE_TOL: f64 = 0.05;

    #[test]
    fn sphere_has_curvature_one_over_radius_and_plane_has_none() {
        let r = 0.4f32;
        let sphere = icosphere(3, r);
        let h = vertex_mean_curvature(&sphere);
        for &k in &h {
            assert!((f64::from(k) * f64::from(r) - 1.0).abs() < SPHERE_TOL, "{k} vs {}", 1.0 / r);
        }
        let flat = TriMesh::new(
            vec![
                Vec3::new(0.0, 0.0, 0.0),
                Vec3::new(1.0, 0.0, 0.0),
                Vec3::new(0.0, 1.0, 0.0),
                Vec3::new(1.0, 1.0, 0.0),
                Vec3::new(0.5, 0.5, 0.0),
            ],
            vec![[0, 1, 4], [1, 3, 4], [3, 2, 4], [2, 0, 4]],
        )
        .expect("mesh");
        assert!(vertex_mean_curvature(&flat)[4].abs() < 1e-6);
        let at = sample_curvature(&sphere, &h, 0, sphere.corners(0)[1]);
        assert!((at - h[sphere.triangles[0][1] as usize]).abs() < 1e-4);
    }
}
