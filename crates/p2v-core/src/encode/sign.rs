//! Inside/outside signs from angle-weighted pseudonormals: (query, closest hit) → ±1.
//!
//! Bærentzen & Aanæs, "Signed distance computation using the angle weighted pseudonormal",
//! IEEE TVCG 11(3), 2005. For a closed, consistently oriented (outward), non-self-intersecting
//! mesh and the true closest point `p` of a query `q`, `sign((q - p) · n)` is the sign of the
//! signed distance when `n` is the pseudonormal of the feature `p` lies in:
//! - face interior: the face normal;
//! - edge interior: the sum of the normals of the faces sharing the edge (each weighted by the
//!   angle π the face spans around the edge, which cancels out);
//! - vertex: the sum of the incident face normals, each weighted by the face's interior angle at
//!   the vertex.
//!
//! Input: a [`TriMesh`] (any frame; indices must be welded, as [`TriMesh::clean`] leaves them,
//! since edges and vertices are keyed by vertex index) and a [`Hit`] from
//! [`crate::geom::closest::MeshBvh`] on the same mesh. Output: `+1.0` outside, `-1.0` inside (SPEC §2).
//!
//! Beyond the theorem: an edge with one face (a hole's rim) gets that face's normal, an edge with
//! three or more faces (non-manifold) the sum of all of them; the sign there is a best guess, and
//! the winding-number sign is the one to trust on such meshes.

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use crate::geom::closest::{Feature, Hit};
use crate::geom::mesh::TriMesh;

/// The pseudonormals of one triangle's seven features, unit length (or zero, see
/// [`Pseudonormals::normal`]).
#[derive(Debug, Clone, Copy)]
struct TriangleNormals {
    face: Vec3,
    /// Edge `e` joins corners `e` and `(e + 1) % 3`.
    edges: [Vec3; 3],
    corners: [Vec3; 3],
}

/// Angle-weighted pseudonormals of every triangle's face, edges and corners (Bærentzen & Aanæs
/// 2005), stored per triangle so that a [`Hit`] finds its normal with one lookup.
///
/// Memory: 84 bytes per triangle.
#[derive(Debug, Clone)]
pub struct Pseudonormals {
    tris: Vec<TriangleNormals>,
    closed_and_oriented: bool,
}

impl Pseudonormals {
    /// The pseudonormals of `mesh`, computed in f64 and stored as f32 unit vectors.
    ///
    /// Edges are keyed by their undirected vertex pair: a boundary edge gets its one face
    /// normal, a non-manifold edge the normalized sum of all incident face normals. Corner angles
    /// are `atan2(|u × v|, u · v)`, accurate for every angle. A zero-area triangle has a zero
    /// face normal and adds nothing to its edges and corners.
    ///
    /// Cost `O(T log T)` (the edges are sorted).
    ///
    /// # Panics
    /// When a triangle has a vertex index out of range (see [`TriMesh::validate`]).
    pub fn new(mesh: &TriMesh) -> Pseudonormals {
        let faces: Vec<DVec3> = (0..mesh.triangles.len())
            .into_par_iter()
            .map(|t| {
                let [a, b, c] = mesh.corners(t).map(Vec3::as_dvec3);
                (b - a).cross(c - a).normalize_or_zero()
            })
            .collect();

        // Corner terms in parallel, summed per vertex in triangle order (deterministic sums).
        let terms: Vec<[DVec3; 3]> = (0..mesh.triangles.len())
            .into_par_iter()
            .map(|t| {
                let p = mesh.corners(t).map(Vec3::as_dvec3);
                std::array::from_fn(|k| {
                    let u = p[(k + 1) % 3] - p[k];
                    let v = p[(k + 2) % 3] - p[k];
                    u.cross(v).length().atan2(u.dot(v)) * faces[t]
                })
            })
            .collect();
        let mut at_vertex = vec![DVec3::ZERO; mesh.positions.len()];
        for (tri, term) in mesh.triangles.iter().zip(&terms) {
            for k in 0..3 {
                at_vertex[tri[k] as usize] += term[k];
            }
        }

        let mut tris: Vec<TriangleNormals> = (0..mesh.triangles.len())
            .into_par_iter()
            .map(|t| TriangleNormals {
                face: faces[t].as_vec3(),
                edges: [Vec3::ZERO; 3],
                corners: mesh.triangles[t]
                    .map(|v| at_vertex[v as usize].normalize_or_zero().as_vec3()),
            })
            .collect();
        // Each edge's faces in triangle order, so the sums do not depend on anything else.
        let mut closed_and_oriented = !mesh.triangles.is_empty();
        mesh.for_each_edge(|edge| {
            closed_and_oriented &=
                edge.len() == 2 && edge[0].runs_up(mesh) != edge[1].runs_up(mesh);
            let sum: DVec3 = edge.iter().map(|h| faces[h.triangle as usize]).sum();
            let n = sum.normalize_or_zero().as_vec3();
            for h in edge {
                tris[h.triangle as usize].edges[usize::from(h.slot)] = n;
            }
        });
        Pseudonormals { tris, closed_and_oriented }
    }

    /// Whether the mesh is closed and consistently oriented: every edge has two triangles,
    /// which run it in opposite directions. The theorem's hypothesis on the topology, the same
    /// as a [`crate::geom::mesh::Topology`] that is watertight without misoriented edges, found
    /// by the edge pass the pseudonormals make anyway.
    pub fn closed_and_oriented(&self) -> bool {
        self.closed_and_oriented
    }

    /// The pseudonormal of the feature `hit` landed on: unit length, or zero where the incident
    /// normals cancel (a zero-area triangle's face, an edge between two opposite faces).
    ///
    /// # Panics
    /// When `hit.triangle` is not a triangle of the mesh these normals were built from.
    pub fn normal(&self, hit: &Hit) -> Vec3 {
        let n = &self.tris[hit.triangle as usize];
        match hit.feature {
            Feature::Face => n.face,
            Feature::Edge(e) => n.edges[usize::from(e)],
            Feature::Vertex(v) => n.corners[usize::from(v)],
        }
    }

    /// The unit face normal of triangle `t` (counter-clockwise = outward), zero for a zero-area
    /// triangle.
    ///
    /// # Panics
    /// When `t` is out of range.
    pub fn face_normal(&self, t: u32) -> Vec3 {
        self.tris[t as usize].face
    }

    /// The sign of the signed distance at `q` given its closest `hit`: `-1.0` inside when
    /// `(q - hit.point) · normal(hit) < 0`, else `+1.0` outside.
    ///
    /// Convention for the undecided cases: a zero dot product — `q` on the surface
    /// (`hit.dist_sq == 0`), or a zero pseudonormal — counts as outside (`+1.0`), and so does a
    /// NaN. Exact (Bærentzen & Aanæs) only when `hit` is the true closest point on a closed,
    /// oriented, non-self-intersecting mesh; within f32 rounding of the surface either answer
    /// may come back.
    pub fn sign(&self, q: Vec3, hit: &Hit) -> f32 {
        if (q - hit.point).dot(self.normal(hit)) < 0.0 { -1.0 } else { 1.0 }
    }
}

#[cfg(test)]
mod tests {
    use glam::{DVec3, Quat, Vec3};
    use rand::Rng;

    use super::*;
    use crate::geom::closest::MeshBvh;
    use crate::geom::closest::test_meshes::{icosphere, in_cube, queries, rng, shared_obj};

    /// Queries whose reference winding number is this close to 1/2 are skipped: there the
    /// reference itself (f64 solid angles of an f32 mesh) is not trustworthy.
    const WINDING_AMBIGUOUS: f64 = 0.1;

    /// Share of hits that must land on edges and corners for a test to count as exercising them.
    const MIN_FEATURE_SHARE: f64 = 0.05;

    /// The cube `[-s, s]^3` as 12 outward triangles, rotated off the axes (so that box and
    /// triangle bounds differ and edges are not axis-aligned).
    fn rotated_cube(s: f32) -> TriMesh {
        let rot = Quat::from_euler(glam::EulerRot::XYZ, 0.3, 0.7, 1.1);
        let positions = (0..8)
            .map(|i| {
                let corner =
                    Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32);
                rot * ((corner * 2.0 - 1.0) * s)
            })
            .collect();
        let quads =
            [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let triangles =
            quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        TriMesh { positions, triangles }
    }

    /// Generalized winding number of `mesh` at `q` in f64 (Van Oosterom & Strackee 1983 solid
    /// angle per triangle): 1 inside a closed outward mesh, 0 outside.
    fn winding_number(mesh: &TriMesh, q: Vec3) -> f64 {
        let q = q.as_dvec3();
        let total: f64 = (0..mesh.triangles.len())
            .map(|t| {
                let [a, b, c]: [DVec3; 3] = mesh.corners(t).map(|p| p.as_dvec3() - q);
                let (la, lb, lc) = (a.length(), b.length(), c.length());
                let num = a.dot(b.cross(c));
                let den = la * lb * lc + a.dot(b) * lc + b.dot(c) * la + c.dot(a) * lb;
                2.0 * num.atan2(den)
            })
            .sum();
        total / (4.0 * std::f64::consts::PI)
    }

    /// Checks `sign` against `inside` for every query and returns how many hits landed on
    /// (faces, edges, corners).
    fn check_signs(
        mesh: &TriMesh,
        qs: &[Vec3],
        inside: impl Fn(Vec3) -> Option<bool>,
    ) -> [usize; 3] {
        let bvh = MeshBvh::build(mesh);
        let normals = Pseudonormals::new(mesh);
        let mut counts = [0usize; 3];
        for (&q, hit) in qs.iter().zip(bvh.closest_many(qs, f32::INFINITY)) {
            let hit = hit.expect("a hit on a non-empty mesh");
            let Some(inside) = inside(q) else { continue };
            let want = if inside { -1.0 } else { 1.0 };
            assert_eq!(normals.sign(q, &hit), want, "q {q:?} hit {hit:?}");
            counts[match hit.feature {
                Feature::Face => 0,
                Feature::Edge(_) => 1,
                Feature::Vertex(_) => 2,
            }] += 1;
        }
        counts
    }

    /// Whether `counts` has enough edge and corner hits to make a test meaningful.
    fn exercises_features(counts: [usize; 3]) -> bool {
        let total = counts.iter().sum::<usize>() as f64;
        counts[1] as f64 >= MIN_FEATURE_SHARE * total
            && counts[2] as f64 >= MIN_FEATURE_SHARE * total
    }

    /// Inside test of a convex mesh: behind every face plane (f64). `None` on a plane.
    fn convex_inside(mesh: &TriMesh, q: Vec3) -> Option<bool> {
        let q = q.as_dvec3();
        let mut inside = true;
        for t in 0..mesh.triangles.len() {
            let [a, b, c] = mesh.corners(t).map(Vec3::as_dvec3);
            let s = (b - a).cross(c - a).dot(q - a);
            if s == 0.0 {
                return None;
            }
            inside &= s < 0.0;
        }
        Some(inside)
    }

    /// Points near the vertices and edge midpoints of `mesh` (offsets up to `r` per axis), where
    /// closest points land on edges and corners.
    fn near_features(mesh: &TriMesh, n: usize, r: f32, seed: u64) -> Vec<Vec3> {
        let mut rng = rng(seed);
        (0..n)
            .map(|_| {
                let tri = mesh.corners(rng.random_range(0..mesh.triangles.len()));
                let k = rng.random_range(0..3);
                let base =
                    if rng.random() { tri[k] } else { tri[k].lerp(tri[(k + 1) % 3], rng.random()) };
                base + in_cube(&mut rng, r)
            })
            .collect()
    }

    #[test]
    fn rotated_cube_signs_near_edges_and_corners() {
        let cube = rotated_cube(0.3);
        let qs = near_features(&cube, 4000, 0.05, 10);
        let counts = check_signs(&cube, &qs, |q| convex_inside(&cube, q));
        assert!(exercises_features(counts), "hits on faces, edges, corners: {counts:?}");
    }

    #[test]
    fn icosphere_signs() {
        let sphere = icosphere(2, 0.4);
        let mut qs = near_features(&sphere, 2000, 0.02, 11);
        qs.extend(queries(&sphere, 2000, 0.05, true, 12));
        let counts = check_signs(&sphere, &qs, |q| convex_inside(&sphere, q));
        assert!(exercises_features(counts), "hits on faces, edges, corners: {counts:?}");
    }

    /// A tall square pyramid (apex up) whose first side is a fan of `k` slivers from the apex.
    ///
    /// Its apex and side edges are sharp (face normals more than 90° apart), where the face
    /// normal alone gives wrong signs; the fan makes a vertex normal that counts triangles instead
    /// of weighting them by angle lean towards the first side, which also gives wrong signs.
    fn spike(k: u32) -> TriMesh {
        let (s, h) = (0.1, 0.4);
        let base = [
            Vec3::new(-s, -s, -h),
            Vec3::new(s, -s, -h),
            Vec3::new(s, s, -h),
            Vec3::new(-s, s, -h),
        ];
        // 0: apex; 1..=k+1: base[0] to base[1] in k steps; then base[2], base[3].
        let mut positions = vec![Vec3::new(0.0, 0.0, h)];
        positions.extend((0..=k).map(|j| base[0].lerp(base[1], j as f32 / k as f32)));
        positions.extend([base[2], base[3]]);
        let (b1, b2, b3) = (k + 1, k + 2, k + 3);
        let mut triangles: Vec<[u32; 3]> = (1..=k).map(|j| [j, j + 1, 0]).collect();
        triangles.extend([[b1, b2, 0], [b2, b3, 0], [b3, 1, 0]]);
        // The base, seen from below (outward -z): a fan from base[3] over the split edge.
        triangles.extend((1..=k).map(|j| [b3, j + 1, j]));
        triangles.push([b3, b2, b1]);
        TriMesh { positions, triangles }
    }

    #[test]
    fn sharp_spike_signs_need_edge_and_angle_weighted_vertex_normals() {
        let mesh = spike(8);
        let topo = mesh.topology();
        assert!(topo.is_watertight() && topo.misoriented_edges == 0 && mesh.signed_volume() > 0.0);
        let mut rng = rng(14);
        let apex = mesh.positions[0];
        // All around the apex (most land on the apex itself) and near the sharp side edges.
        let mut qs: Vec<Vec3> = (0..1500).map(|_| apex + in_cube(&mut rng, 0.05)).collect();
        qs.extend(near_features(&mesh, 1500, 0.02, 16));
        let counts = check_signs(&mesh, &qs, |q| convex_inside(&mesh, q));
        assert!(exercises_features(counts), "hits on faces, edges, corners: {counts:?}");
    }

    /// A closed non-convex mesh (concave edges and saddle vertices), against the winding number.
    fn check_real_mesh(name: &str, n: usize, seed: u64) {
        let mesh = shared_obj(name);
        let mut qs = near_features(&mesh, n / 2, 0.01, seed);
        qs.extend(queries(&mesh, n / 2, 0.02, true, seed + 1));
        let counts = check_signs(&mesh, &qs, |q| {
            let w = winding_number(&mesh, q);
            ((w - 0.5).abs() > WINDING_AMBIGUOUS).then_some(w > 0.5)
        });
        assert!(exercises_features(counts), "{name}: hits on faces, edges, corners: {counts:?}");
    }

    #[test]
    fn spot_signs_match_winding_number() {
        check_real_mesh("spot.obj", 1200, 13);
    }

    #[test]
    fn fandisk_signs_match_winding_number() {
        check_real_mesh("fandisk.obj", 800, 15);
    }

    #[test]
    fn closed_and_oriented_is_the_topologys_verdict() {
        let cube = rotated_cube(0.5);
        let mut open = cube.clone();
        open.triangles.pop();
        let mut flipped = cube.clone();
        flipped.triangles[3].swap(1, 2);
        // A third triangle on one edge of the cube, towards a new vertex.
        let mut fin = cube.clone();
        let [a, b, _] = fin.triangles[0];
        fin.positions.push(Vec3::splat(2.0));
        fin.triangles.push([a, b, fin.positions.len() as u32 - 1]);
        let empty = TriMesh { positions: vec![], triangles: vec![] };
        let cases = [
            ("cube", cube, true),
            ("open", open, false),
            ("flipped", flipped, false),
            ("fin", fin, false),
            ("empty", empty, false),
            ("spot", shared_obj("spot.obj"), true),
        ];
        for (name, mesh, expected) in cases {
            let topo = mesh.topology();
            let verdict = topo.is_watertight() && topo.misoriented_edges == 0;
            assert_eq!(Pseudonormals::new(&mesh).closed_and_oriented(), verdict, "{name}");
            assert_eq!(verdict, expected, "{name}: {topo:?}");
        }
    }

    #[test]
    fn pseudonormal_conventions() {
        let cube = rotated_cube(0.5);
        let normals = Pseudonormals::new(&cube);
        for t in 0..12u32 {
            assert!((normals.face_normal(t).length() - 1.0).abs() < 1e-6);
        }
        // A corner of the cube: the angle-weighted sum of its three faces points along the
        // diagonal, whichever triangle (two per face) reports it.
        let bvh = MeshBvh::build(&cube);
        let corner = cube.positions[7];
        let q = corner * 1.5;
        let hit = bvh.closest(q, f32::INFINITY).expect("a hit");
        assert_eq!(
            (hit.point, hit.feature),
            (
                corner,
                Feature::Vertex(
                    cube.triangles[hit.triangle as usize]
                        .iter()
                        .position(|&v| v == 7)
                        .expect("corner 7 of the hit triangle") as u8
                )
            )
        );
        assert!((normals.normal(&hit) - corner.normalize()).length() < 1e-6);
        // On the surface: zero dot product, outside by convention.
        let on = Hit { point: corner, dist_sq: 0.0, ..hit };
        assert_eq!(normals.sign(corner, &on), 1.0);

        // One open triangle: its boundary edges and corners take its own face normal.
        let tri =
            TriMesh { positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y], triangles: vec![[0, 1, 2]] };
        let normals = Pseudonormals::new(&tri);
        let bvh = MeshBvh::build(&tri);
        for q in [Vec3::new(0.5, -1.0, -0.1), Vec3::new(-1.0, -1.0, 0.1), Vec3::new(0.2, 0.2, 1.0)]
        {
            let hit = bvh.closest(q, f32::INFINITY).expect("a hit");
            assert_eq!(normals.normal(&hit), Vec3::Z, "q {q:?} hit {hit:?}");
            assert_eq!(normals.sign(q, &hit), q.z.signum());
        }
    }
}
