//! Closest points on a triangle mesh: point → (closest surface point, triangle, feature).
//!
//! Input: a [`TriMesh`] in any frame (the normalized cube in the pipeline) and query points in
//! the same frame. Output: the closest point, its squared distance (units of that frame
//! squared), the triangle it lies on and the [`Feature`] of that triangle (face interior, edge,
//! corner) — the feature is what [`crate::encode::sign`] needs to pick the right pseudonormal.
//!
//! - [`closest_on_triangle`] follows Ericson, *Real-Time Collision Detection* (2005), §5.1.5
//!   "Closest point on triangle to point": the query is classified into one of the seven Voronoi
//!   regions of the triangle (3 corners, 3 edges, the face), then projected; the edge tests use
//!   unit normals prepared in f64, which keeps slivers accurate (see the function).
//! - [`MeshBvh`] is a depth-first branch-and-bound over an obvhs BVH2 (a PLOC build, at most
//!   [`MAX_PRIMS_PER_LEAF`] triangles per leaf): the nearer child box is visited first and a box
//!   is skipped once its squared distance exceeds the best triangle distance found so far.
//!
//! Results are exact with respect to the f32 triangle routine: [`MeshBvh::closest`] returns
//! bit-for-bit what a brute-force scan over all triangles returns (smallest `dist_sq`, then the
//! smallest triangle index), whatever the tree looks like. This is what makes the results
//! independent of the thread count (obvhs' parallel build may shape the tree differently).
//!
//! Cost: build `O(T log T)` for `T` triangles; a query is `O(log T)` typical for points near the
//! surface (a handful of leaves), slower for points far from it, where many boxes are about as
//! near as the nearest triangle; pass a `max_dist_sq` cap when only near hits matter.

use std::time::Duration;

use glam::{Vec3, Vec3A};
use obvhs::{
    BvhBuildParams,
    bvh2::{Bvh2, builder::build_bvh2_from_tris},
    triangle::Triangle,
};
use rayon::prelude::*;

use crate::geom::mesh::TriMesh;

/// Largest number of triangles in one BVH leaf. Small leaves keep the per-leaf triangle tests
/// few; obvhs' presets go up to 8, more makes near-surface queries slower.
pub const MAX_PRIMS_PER_LEAF: u32 = 8;

/// Where a closest point landed on its triangle. Edge `e` joins corners `e` and `(e + 1) % 3`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Feature {
    /// The relative interior of the triangle: the query projects orthogonally inside it.
    Face,
    /// The relative interior of edge `e` (corners `e` and `(e + 1) % 3`), `e < 3`.
    Edge(u8),
    /// Corner `v` of the triangle, `v < 3`; the point is then exactly that corner.
    Vertex(u8),
}

/// The result of a closest-point query on a mesh.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// The closest point on the mesh, same frame as the query.
    pub point: Vec3,
    /// Index of the triangle `point` lies on (into `TriMesh::triangles`).
    pub triangle: u32,
    /// The feature of `triangle` that `point` lies on.
    pub feature: Feature,
    /// Squared distance from the query to `point`, as computed in f32 (`(q - point)²`).
    pub dist_sq: f32,
}

/// The closest point on triangle `tri = [a, b, c]` to `q`, and the feature it lies on.
///
/// The Voronoi-region method of Ericson, *Real-Time Collision Detection*, §5.1.5: the query is
/// classified into a corner, edge or face region and projected onto that feature (edges as in
/// §5.1.2). Any frame, either orientation.
///
/// Robustness: Ericson's listing classifies with products of dot products (unnormalized
/// barycentrics), whose rounding error grows like `1/sin²θ` on thin triangles; in f32 it misses
/// by 1e-3 on a cap of height ratio 1e-2 and by 0.2 (of a unit-sized triangle) on a needle of
/// angle 5e-6 rad. Here the edge tests are signed in-plane distances to the edge lines, with
/// unit edge normals computed in f64 (where the cross product of f32 corners is exact up to one
/// rounding), so classification and point are accurate to a few f32 ulps of the coordinates for
/// any shape (measured: ≤ 1.4e-7 per unit of coordinate magnitude). Ericson's corner tests
/// (plain dot products) guard the face case against a needle's nearly parallel edge lines.
///
/// Labels: [`Feature::Vertex`] returns that corner exactly; [`Feature::Edge`] is a point strictly
/// between the edge's corners; [`Feature::Face`] only when the projection is strictly inside all
/// three edge lines. A degenerate triangle (repeated or collinear corners, zero normal) is
/// treated as its three segments and never reports [`Feature::Face`].
pub fn closest_on_triangle(q: Vec3, tri: [Vec3; 3]) -> (Vec3, Feature) {
    PreparedTriangle::new(tri).closest(q)
}

/// Every triangle of a mesh prepared once (normals in `f64`, rounded once) for many
/// [`closest_on_triangle`] queries per triangle, with identical results. `28` floats per
/// triangle; built in parallel.
pub struct PreparedTriangles {
    tris: Vec<PreparedTriangle>,
    /// Largest absolute corner coordinate: the scale of the rounding errors of the triangle
    /// test.
    scale: f32,
}

impl PreparedTriangles {
    /// Prepares the triangles of `mesh`, in mesh order.
    pub fn new(mesh: &TriMesh) -> PreparedTriangles {
        Self::of((0..mesh.triangles.len()).into_par_iter().map(|t| mesh.corners(t)))
    }

    /// Prepares the triangles `corners`, in their order.
    fn of(corners: impl IndexedParallelIterator<Item = [Vec3; 3]>) -> PreparedTriangles {
        let tris: Vec<PreparedTriangle> = corners.map(PreparedTriangle::new).collect();
        // A maximum of magnitudes: the same in any order.
        let scale = tris
            .par_iter()
            .map(|t| t.corners.iter().fold(0.0f32, |m, p| m.max(p.abs().max_element())))
            .reduce(|| 0.0, f32::max);
        PreparedTriangles { tris, scale }
    }

    /// A search for the closest of the triangles that will be offered to `q`
    /// ([`Nearest::offer`]).
    pub fn nearest(&self, q: Vec3) -> Nearest {
        Nearest::new(q, self.scale, f32::INFINITY)
    }

    /// [`closest_on_triangle`] of `q` on triangle `t`.
    #[inline]
    pub fn closest(&self, t: u32, q: Vec3) -> (Vec3, Feature) {
        self.tris[t as usize].closest(q)
    }

    /// The plane of triangle `t` as its unit normal and a point on it: the distance from the
    /// plane bounds the distance from the triangle from below, up to rounding. The normal is
    /// zero for a degenerate triangle.
    #[inline]
    pub fn plane(&self, t: u32) -> (Vec3, Vec3) {
        let tri = &self.tris[t as usize];
        (tri.normal, tri.corners[0])
    }
}

/// The closest of the triangles offered to a query point, one at a time
/// ([`PreparedTriangles::nearest`]): the smallest `dist_sq`, then the smallest triangle index,
/// whatever the order of the offers, as a scan of [`closest_on_triangle`] over them would find.
/// A triangle whose plane lies farther than the best distance so far, by more than the
/// rounding slack of both distances, could neither beat nor tie it, and is passed over without
/// its closest point: one dot product instead of the whole test. [`MeshBvh`] prunes its boxes
/// by the same bound.
pub struct Nearest {
    q: Vec3,
    /// Absolute rounding slack of distances at `q` ([`PRUNE_ABS`]).
    tol: f32,
    /// [`prune_bound`] of the best distance so far.
    bound: f32,
    /// The best hit so far: triangle `u32::MAX` and the distance searched within before the
    /// first.
    pub best: Hit,
}

impl Nearest {
    /// A search within `sqrt(max_dist_sq)` of `q` (inclusive) among triangles whose corners are
    /// at most `scale` in magnitude.
    fn new(q: Vec3, scale: f32, max_dist_sq: f32) -> Nearest {
        let tol = PRUNE_ABS * scale.max(q.abs().max_element());
        let best =
            Hit { point: q, triangle: u32::MAX, feature: Feature::Face, dist_sq: max_dist_sq };
        Nearest { q, tol, bound: prune_bound(max_dist_sq, tol), best }
    }

    /// Considers triangle `t` of `tris`.
    #[inline]
    pub fn offer(&mut self, tris: &PreparedTriangles, t: u32) {
        self.consider(&tris.tris[t as usize], t);
    }

    /// Considers `tri`, triangle `t` of its mesh.
    #[inline]
    fn consider(&mut self, tri: &PreparedTriangle, t: u32) {
        // Zero normal (degenerate): never skipped.
        let h = tri.normal.dot(self.q - tri.corners[0]);
        if h * h > self.bound {
            return;
        }
        let (point, feature) = tri.closest(self.q);
        let d = (point - self.q).length_squared();
        let best = &self.best;
        if d < best.dist_sq || (d == best.dist_sq && t < best.triangle) {
            self.best = Hit { point, triangle: t, feature, dist_sq: d };
            self.bound = prune_bound(d, self.tol);
        }
    }

    /// The best hit, if any triangle was within the distance searched.
    fn found(&self) -> Option<Hit> {
        (self.best.triangle != u32::MAX).then_some(self.best)
    }
}

/// The squared distance past which a candidate's rounded distance can neither beat nor tie
/// the rounded best one `best_d`, with `tol` the absolute slack at the query
/// ([`PRUNE_REL`], [`PRUNE_ABS`]).
#[inline]
fn prune_bound(best_d: f32, tol: f32) -> f32 {
    let r = best_d.sqrt() * (1.0 + PRUNE_REL) + tol;
    r * r
}

/// A triangle with the f64-derived unit normals that make its closest-point test robust.
#[derive(Debug, Clone, Copy)]
struct PreparedTriangle {
    corners: [Vec3; 3],
    /// Unit normal, counter-clockwise; zero for a degenerate triangle.
    normal: Vec3,
    /// Unit in-plane outward normal of edge `e` (corner `e` to `(e + 1) % 3`); zero when
    /// degenerate, which makes every edge "facing" the query (see [`PreparedTriangle::closest`]).
    outward: [Vec3; 3],
}

impl PreparedTriangle {
    fn new(corners: [Vec3; 3]) -> Self {
        let p = corners.map(Vec3::as_dvec3);
        let e = [p[1] - p[0], p[2] - p[1], p[0] - p[2]];
        // In f64 the differences of f32 coordinates and their products are exact (for
        // coordinates of similar magnitude), so n is rounded once: accurate for any sliver.
        let n = e[0].cross(e[1]);
        PreparedTriangle {
            corners,
            normal: n.normalize_or_zero().as_vec3(),
            outward: e.map(|ek| ek.cross(n).normalize_or_zero().as_vec3()),
        }
    }

    fn closest(&self, q: Vec3) -> (Vec3, Feature) {
        let [a, b, c] = self.corners;
        // Signed in-plane distance of q's projection beyond each edge line (> 0: outside).
        let beyond =
            [self.outward[0].dot(q - a), self.outward[1].dot(q - b), self.outward[2].dot(q - c)];
        if beyond.iter().all(|&d| d < 0.0) {
            // Inside all three lines. On a needle two lines meet at a tiny angle, and a query
            // far past the tip can pass both by rounding; Ericson's corner tests catch it.
            if let Some(v) = corner_region(q, self.corners) {
                return (self.corners[v as usize], Feature::Vertex(v));
            }
            return (q - self.normal * self.normal.dot(q - a), Feature::Face);
        }
        // Outside the face region: the nearest point of a convex polygon to an outside point
        // lies on an edge whose line separates them, so only those edges are tried.
        let mut best = (a, Feature::Vertex(0));
        let mut best_d = f32::INFINITY;
        for e in 0..3u8 {
            if beyond[e as usize] >= 0.0 {
                let cand = on_segment(q, self.corners, e);
                let d = (q - cand.0).length_squared();
                if d < best_d {
                    best_d = d;
                    best = cand;
                }
            }
        }
        best
    }
}

/// Ericson §5.1.5 corner regions: `q` is behind both edges leaving a corner.
#[inline]
fn corner_region(q: Vec3, t: [Vec3; 3]) -> Option<u8> {
    (0..3u8).find(|&v| {
        let (p, next, prev) = (t[v as usize], t[(v as usize + 1) % 3], t[(v as usize + 2) % 3]);
        let pq = q - p;
        pq.dot(next - p) <= 0.0 && pq.dot(prev - p) <= 0.0
    })
}

/// The closest point to `q` on edge `e` of `t` (Ericson §5.1.2), labelled a corner when it
/// clamps to an end.
#[inline]
fn on_segment(q: Vec3, t: [Vec3; 3], e: u8) -> (Vec3, Feature) {
    let (p0, p1) = (t[e as usize], t[(e as usize + 1) % 3]);
    let d = p1 - p0;
    let len_sq = d.dot(d);
    let s = if len_sq > 0.0 { (q - p0).dot(d) / len_sq } else { 0.0 };
    if s <= 0.0 {
        (p0, Feature::Vertex(e))
    } else if s >= 1.0 {
        (p1, Feature::Vertex((e + 1) % 3))
    } else {
        (p0 + d * s, Feature::Edge(e))
    }
}

/// A BVH over a mesh's triangles for closest-point queries.
///
/// Owns a copy of the triangle corners with their prepared unit normals (84 bytes per triangle,
/// stored in leaf order so that a leaf's triangles are contiguous in memory) and the obvhs tree;
/// obvhs' types do not leak out of this module.
pub struct MeshBvh {
    bvh: Bvh2,
    /// The triangle in each BVH primitive slot (`bvh.primitive_indices` order).
    tris: PreparedTriangles,
    /// For each mesh triangle, its slot in `tris`.
    slot_of: Vec<u32>,
}

/// Relative error allowed on the square root of the best distance when pruning. The squared
/// distances of a box and of a triangle are each within a few f32 ulps (`ε = 1.2e-7`) of their
/// exact values; `1e-6 ≈ 8ε` covers both and the rounding of the bound itself.
const PRUNE_REL: f32 = 1e-6;

/// Absolute error allowed on distances when pruning, per unit of coordinate magnitude. The
/// triangle routine returns a point within a few `ε·max|x|` of the triangle (rounded differences,
/// unit normals rounded to f32); pruning with this much slack never skips a triangle that could
/// win.
const PRUNE_ABS: f32 = 32.0 * f32::EPSILON;

impl MeshBvh {
    /// Builds the BVH over all triangles of `mesh` (degenerate ones included).
    ///
    /// Cost `O(T log T)`, parallel (rayon) inside obvhs. An empty mesh gives an empty BVH whose
    /// queries all return `None`.
    ///
    /// # Panics
    /// When a triangle has a vertex index out of range (see [`TriMesh::validate`]).
    pub fn build(mesh: &TriMesh) -> MeshBvh {
        let tris: Vec<[Vec3; 3]> = (0..mesh.triangles.len()).map(|t| mesh.corners(t)).collect();
        if tris.is_empty() {
            let empty = PreparedTriangles::of(tris.into_par_iter());
            return MeshBvh { bvh: Bvh2::default(), tris: empty, slot_of: Vec::new() };
        }
        let prims: Vec<Triangle> = tris
            .iter()
            .map(|&[a, b, c]| Triangle { v0: a.into(), v1: b.into(), v2: c.into() })
            .collect();
        let params = BvhBuildParams {
            // No spatial splits: every triangle sits in exactly one leaf, so node boxes are the
            // exact bounds of their triangles and `primitive_indices` is a permutation.
            pre_split: false,
            max_prims_per_leaf: MAX_PRIMS_PER_LEAF,
            ..BvhBuildParams::medium_build()
        };
        let bvh = build_bvh2_from_tris(&prims, params, &mut Duration::default());
        let prepared =
            PreparedTriangles::of(bvh.primitive_indices.par_iter().map(|&t| tris[t as usize]));
        let mut slot_of = vec![0u32; tris.len()];
        for (slot, &t) in bvh.primitive_indices.iter().enumerate() {
            slot_of[t as usize] = slot as u32;
        }
        debug_assert_eq!(prepared.tris.len(), tris.len(), "obvhs must keep one slot per triangle");
        MeshBvh { bvh, tris: prepared, slot_of }
    }

    /// The nearest point of the mesh within `sqrt(max_dist_sq)` of `q` (inclusive), or `None`.
    ///
    /// `max_dist_sq = f32::INFINITY` means unbounded. Among triangles at the same `dist_sq` the
    /// smallest triangle index wins, so the result is deterministic and equals a brute-force scan
    /// with [`closest_on_triangle`]. A query on the surface gets a `dist_sq` of the order of f32
    /// rounding (exactly 0 on a corner). A non-finite query or a negative or NaN `max_dist_sq`
    /// gives `None`.
    ///
    /// Cost `O(log T)` typical near the surface; allocates a small traversal stack (use
    /// [`MeshBvh::closest_many`] for batches).
    pub fn closest(&self, q: Vec3, max_dist_sq: f32) -> Option<Hit> {
        self.closest_with_stack(q, max_dist_sq, &mut Vec::new())
    }

    /// [`MeshBvh::closest`] for every query, in parallel (rayon), results in query order.
    ///
    /// Each query is answered independently and exactly as [`MeshBvh::closest`] would, so the
    /// output does not depend on the number of threads.
    pub fn closest_many(&self, queries: &[Vec3], max_dist_sq: f32) -> Vec<Option<Hit>> {
        queries
            .par_iter()
            .map_init(Vec::new, |stack, &q| self.closest_with_stack(q, max_dist_sq, stack))
            .collect()
    }

    /// The corners of triangle `t`, as given to [`MeshBvh::build`].
    ///
    /// # Panics
    /// When `t >= self.len()`.
    pub fn triangle(&self, t: u32) -> [Vec3; 3] {
        self.tris.tris[self.slot_of[t as usize] as usize].corners
    }

    /// Number of triangles.
    pub fn len(&self) -> usize {
        self.tris.tris.len()
    }

    /// Whether the mesh had no triangles.
    pub fn is_empty(&self) -> bool {
        self.tris.tris.is_empty()
    }

    /// Depth-first branch-and-bound, nearer child first, with a caller-owned stack of
    /// `(node, squared box distance)`.
    fn closest_with_stack(
        &self,
        q: Vec3,
        max_dist_sq: f32,
        stack: &mut Vec<(u32, f32)>,
    ) -> Option<Hit> {
        let nodes = &self.bvh.nodes;
        if nodes.is_empty() || !q.is_finite() || max_dist_sq.is_nan() || max_dist_sq < 0.0 {
            return None;
        }
        let qa = Vec3A::from(q);
        let box_dist_sq = |n: u32| {
            let aabb = &nodes[n as usize].aabb;
            (aabb.min - qa).max(qa - aabb.max).max(Vec3A::ZERO).length_squared()
        };
        // Rounding slack: a box is pruned only when even the rounded distances of its triangles
        // could not tie the best one, which keeps the result equal to a brute-force scan.
        let mut nearest = Nearest::new(q, self.tris.scale, max_dist_sq);
        stack.clear();
        stack.push((0, box_dist_sq(0)));
        while let Some((n, d)) = stack.pop() {
            if d > nearest.bound {
                continue;
            }
            let node = &nodes[n as usize];
            if node.prim_count == 0 {
                let (l, r) = (node.first_index, node.first_index + 1);
                let (dl, dr) = (box_dist_sq(l), box_dist_sq(r));
                // Push the farther child first so the nearer one is explored first.
                let ((near, dn), (far, df)) =
                    if dl <= dr { ((l, dl), (r, dr)) } else { ((r, dr), (l, dl)) };
                if df <= nearest.bound {
                    stack.push((far, df));
                }
                if dn <= nearest.bound {
                    stack.push((near, dn));
                }
                continue;
            }
            let first = node.first_index as usize;
            for slot in first..first + node.prim_count as usize {
                nearest.consider(&self.tris.tris[slot], self.bvh.primitive_indices[slot]);
            }
        }
        nearest.found()
    }
}

/// Meshes and references shared by the tests of `closest` and `sign`.
#[cfg(test)]
pub(crate) mod test_meshes {
    use glam::Vec3;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64;

    use crate::geom::mesh::TriMesh;
    use crate::geom::normalize::{DEFAULT_MARGIN, Normalization};

    /// A seeded generator, so that every failure reproduces.
    pub fn rng(seed: u64) -> Pcg64 {
        Pcg64::seed_from_u64(seed)
    }

    /// A uniform point in the cube `[-r, r]^3`.
    pub fn in_cube(rng: &mut Pcg64, r: f32) -> Vec3 {
        Vec3::new(rng.random_range(-r..r), rng.random_range(-r..r), rng.random_range(-r..r))
    }

    /// An icosphere of radius `r`: the icosahedron subdivided `levels` times, outward triangles.
    pub fn icosphere(levels: u32, r: f32) -> TriMesh {
        let g = (1.0 + 5f32.sqrt()) / 2.0;
        let mut positions: Vec<Vec3> = [
            [-1.0, g, 0.0],
            [1.0, g, 0.0],
            [-1.0, -g, 0.0],
            [1.0, -g, 0.0],
            [0.0, -1.0, g],
            [0.0, 1.0, g],
            [0.0, -1.0, -g],
            [0.0, 1.0, -g],
            [g, 0.0, -1.0],
            [g, 0.0, 1.0],
            [-g, 0.0, -1.0],
            [-g, 0.0, 1.0],
        ]
        .iter()
        .map(|&p| Vec3::from(p).normalize())
        .collect();
        let mut triangles: Vec<[u32; 3]> = vec![
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ];
        for _ in 0..levels {
            let mut mid = std::collections::HashMap::new();
            let mut midpoint = |a: u32, b: u32, positions: &mut Vec<Vec3>| {
                *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                    positions
                        .push(((positions[a as usize] + positions[b as usize]) * 0.5).normalize());
                    positions.len() as u32 - 1
                })
            };
            triangles = triangles
                .iter()
                .flat_map(|&[a, b, c]| {
                    let ab = midpoint(a, b, &mut positions);
                    let bc = midpoint(b, c, &mut positions);
                    let ca = midpoint(c, a, &mut positions);
                    [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
                })
                .collect();
        }
        TriMesh { positions: positions.iter().map(|&p| p * r).collect(), triangles }
    }

    /// A test mesh from the repository's `tests/data/meshes` (or `$P2V_MESHES`), normalized
    /// into the unit cube.
    ///
    /// A minimal OBJ reader (the loader lives elsewhere): `v x y z` and `f a/b/c ...` lines,
    /// 1-based indices, polygons fan-triangulated.
    pub fn shared_obj(name: &str) -> TriMesh {
        let dir = std::env::var("P2V_MESHES").unwrap_or_else(|_| {
            concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/meshes").to_owned()
        });
        let path = format!("{dir}/{name}");
        let text = std::fs::read_to_string(&path).expect("the shared test meshes are readable");
        let mut mesh = TriMesh::default();
        for line in text.lines() {
            let mut words = line.split_whitespace();
            match words.next() {
                Some("v") => {
                    let xyz: Vec<f32> =
                        words.take(3).map(|w| w.parse().expect("a float coordinate")).collect();
                    mesh.positions.push(Vec3::new(xyz[0], xyz[1], xyz[2]));
                }
                Some("f") => {
                    let idx: Vec<u32> = words
                        .map(|w| {
                            let i: u32 = w.split('/').next().and_then(|i| i.parse().ok()).expect(
                                "a positive 1-based vertex index (this reader has no negatives)",
                            );
                            i - 1
                        })
                        .collect();
                    for k in 1..idx.len() - 1 {
                        mesh.triangles.push([idx[0], idx[k], idx[k + 1]]);
                    }
                }
                _ => {}
            }
        }
        mesh.validate().expect("a valid test mesh");
        Normalization::fit(&mesh, DEFAULT_MARGIN).expect("a mesh with extent").apply(&mesh)
    }

    /// A point on triangle `tri` with uniform barycentric coordinates.
    pub fn on_triangle(rng: &mut Pcg64, tri: [Vec3; 3]) -> Vec3 {
        let (mut u, mut v): (f32, f32) = (rng.random(), rng.random());
        if u + v > 1.0 {
            (u, v) = (1.0 - u, 1.0 - v);
        }
        tri[0] + (tri[1] - tri[0]) * u + (tri[2] - tri[0]) * v
    }

    /// Queries near the surface of `mesh` (surface points plus noise of up to `noise` per axis)
    /// and, with `far`, every fourth one far from it (uniform in three times the unit cube).
    pub fn queries(mesh: &TriMesh, n: usize, noise: f32, far: bool, seed: u64) -> Vec<Vec3> {
        let mut rng = rng(seed);
        (0..n)
            .map(|i| {
                if far && i % 4 == 3 {
                    in_cube(&mut rng, 1.5)
                } else {
                    let t = rng.random_range(0..mesh.triangles.len());
                    on_triangle(&mut rng, mesh.corners(t)) + in_cube(&mut rng, noise)
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use glam::{DVec3, Vec3};
    use rand::Rng;
    use rayon::ThreadPoolBuilder;

    use super::test_meshes::{icosphere, in_cube, on_triangle, queries, rng, shared_obj};
    use super::*;

    /// Allowed error of the f32 routine against the f64 reference, as a distance per unit of
    /// coordinate magnitude: 8 ulps (measured worst: 1.4e-7 per unit on caps and needles of
    /// height ratio 1e-2 down to 1e-9), far below any wrong-region error.
    const TRI_DIST_TOL: f64 = 8.0 * f32::EPSILON as f64;

    /// Margin (in barycentric or edge-parameter units) within which a reference label counts
    /// as ambiguous: the f32 routine may then fall on either side of the region boundary.
    const LABEL_MARGIN: f64 = 1e-3;

    /// Closest point on segment `p0 p1` in f64, with its parameter.
    fn segment_ref(q: DVec3, p0: DVec3, p1: DVec3) -> (DVec3, f64) {
        let d = p1 - p0;
        let t = if d.length_squared() > 0.0 { (q - p0).dot(d) / d.length_squared() } else { 0.0 };
        let t = t.clamp(0.0, 1.0);
        (p0 + d * t, t)
    }

    /// The f64 reference: the plane projection when it falls inside, else the nearest of the
    /// three segment projections; with the expected label, `None` where the label is ambiguous.
    fn triangle_ref(q: Vec3, tri: [Vec3; 3]) -> (DVec3, Option<Feature>) {
        let q = q.as_dvec3();
        let [a, b, c] = tri.map(Vec3::as_dvec3);
        let n = (b - a).cross(c - a);
        let area2 = n.length_squared();
        // f32 corners make f64 edge differences and their products exact, so n is accurate to
        // f64 rounding even for a sliver; so are the projection and the sub-area signs.
        if area2 > 0.0 {
            let p = q - n * (q - a).dot(n) / area2;
            // Barycentrics of p by signed sub-areas.
            let w = [(b - p).cross(c - p), (c - p).cross(a - p), (a - p).cross(b - p)]
                .map(|x| x.dot(n) / area2);
            if w.iter().all(|&x| x >= 0.0) {
                let label = w.iter().all(|&x| x > LABEL_MARGIN).then_some(Feature::Face);
                return (p, label);
            }
        }
        let mut best = (DVec3::ZERO, f64::INFINITY, None);
        for e in 0..3 {
            let (p0, p1) = ([a, b, c][e], [a, b, c][(e + 1) % 3]);
            let (p, t) = segment_ref(q, p0, p1);
            let d = (q - p).length_squared();
            if d < best.1 {
                let label = if t <= 0.0 {
                    Some(Feature::Vertex(e as u8))
                } else if t >= 1.0 {
                    Some(Feature::Vertex((e as u8 + 1) % 3))
                } else if t > LABEL_MARGIN && t < 1.0 - LABEL_MARGIN {
                    Some(Feature::Edge(e as u8))
                } else {
                    None
                };
                best = (p, d, label);
            }
        }
        (best.0, best.2)
    }

    /// A random triangle: general, obtuse, sliver (nearly collinear) or exactly degenerate.
    fn random_triangle(rng: &mut rand_pcg::Pcg64, kind: u32) -> [Vec3; 3] {
        let a = in_cube(rng, 1.0);
        let b = in_cube(rng, 1.0);
        match kind {
            0 => [a, b, in_cube(rng, 1.0)],
            // Obtuse: the third corner close to the middle of ab, a little off the line.
            1 => [a, b, a.lerp(b, rng.random_range(0.2..0.8)) + in_cube(rng, 0.05)],
            // Sliver: a cap (third corner between a and b) or a needle (beyond b), off the line
            // by 1e-2 down to 1e-9 of its length.
            2 => {
                let off = 10f32.powf(rng.random_range(-9.0..-2.0));
                let t = if rng.random() {
                    rng.random_range(0.05..0.95)
                } else {
                    rng.random_range(1.05..2.0)
                };
                [a, b, a.lerp(b, t) + in_cube(rng, off)]
            }
            // Degenerate: a repeated corner, the midpoint, or on the line up to rounding.
            _ => [
                a,
                b,
                match rng.random_range(0..3) {
                    0 => a,
                    1 => (a + b) * 0.5,
                    _ => a.lerp(b, rng.random_range(-1.0..2.0)),
                },
            ],
        }
    }

    #[test]
    fn triangle_matches_reference_and_labels() {
        let mut rng = rng(1);
        let mut labelled = [0usize; 3];
        for i in 0..40_000 {
            let kind = i % 4;
            let tri = random_triangle(&mut rng, kind);
            // Half near the triangle (mostly face and edge regions), half anywhere.
            let q = if i % 8 < 4 {
                on_triangle(&mut rng, tri) + in_cube(&mut rng, 0.5)
            } else {
                in_cube(&mut rng, 2.0)
            };
            let (p, feature) = closest_on_triangle(q, tri);
            let (r, label) = triangle_ref(q, tri);
            let scale = f64::from(
                tri.iter().fold(q.abs().max_element(), |m, v| m.max(v.abs().max_element())),
            );
            let got = (q.as_dvec3() - p.as_dvec3()).length();
            let want = (q.as_dvec3() - r).length();
            assert!(
                (got - want).abs() <= TRI_DIST_TOL * scale,
                "kind {kind}: q {q:?} tri {tri:?}: distance {got} vs reference {want}"
            );
            // The point must be where the label says, exactly for corners.
            match feature {
                Feature::Vertex(v) => {
                    assert_eq!(p, tri[v as usize], "corner label, q {q:?} tri {tri:?}")
                }
                Feature::Edge(e) => {
                    let (p0, p1) =
                        (tri[e as usize].as_dvec3(), tri[(e as usize + 1) % 3].as_dvec3());
                    let off = (segment_ref(p.as_dvec3(), p0, p1).0 - p.as_dvec3()).length();
                    assert!(off <= TRI_DIST_TOL * scale, "edge label off its edge by {off}");
                }
                Feature::Face => {
                    let [a, b, c] = tri.map(Vec3::as_dvec3);
                    assert_ne!(
                        (b - a).cross(c - a),
                        DVec3::ZERO,
                        "a zero-normal triangle has no face"
                    );
                }
            }
            if kind < 2
                && let Some(label) = label
            {
                assert_eq!(feature, label, "kind {kind}: q {q:?} tri {tri:?}");
                labelled[match label {
                    Feature::Face => 0,
                    Feature::Edge(_) => 1,
                    Feature::Vertex(_) => 2,
                }] += 1;
            }
        }
        assert!(labelled.iter().all(|&n| n > 1000), "every region is exercised: {labelled:?}");
    }

    #[test]
    fn triangle_points_on_features_label_exactly() {
        let tri = [Vec3::ZERO, Vec3::X, Vec3::Y];
        let up = Vec3::Z;
        assert_eq!(
            closest_on_triangle(Vec3::new(0.25, 0.25, 1.0), tri),
            (Vec3::new(0.25, 0.25, 0.0), Feature::Face)
        );
        assert_eq!(
            closest_on_triangle(Vec3::new(0.5, -1.0, 0.0), tri),
            (Vec3::new(0.5, 0.0, 0.0), Feature::Edge(0))
        );
        assert_eq!(closest_on_triangle(Vec3::new(1.0, 1.0, 0.3), tri).1, Feature::Edge(1));
        assert_eq!(
            closest_on_triangle(Vec3::new(-1.0, 0.5, 0.0), tri),
            (Vec3::new(0.0, 0.5, 0.0), Feature::Edge(2))
        );
        for (v, corner) in tri.iter().enumerate() {
            // Straight out from the corner, away from the centroid.
            let q = *corner + (*corner - Vec3::splat(1.0 / 3.0)) + up;
            assert_eq!(closest_on_triangle(q, tri), (*corner, Feature::Vertex(v as u8)));
            assert_eq!(closest_on_triangle(*corner, tri), (*corner, Feature::Vertex(v as u8)));
        }
    }

    /// Slivers on which Ericson's product formulation in f32 missed: three collinear up to
    /// rounding (its face branch reached with noise weights, off by 0.1 to 0.3) and a needle of
    /// angle 5e-6 rad (wrong edge region, off by 0.22).
    #[test]
    fn sliver_regressions() {
        let cases = [
            (
                [
                    Vec3::new(-0.5925174, 0.3031485, 0.3560512),
                    Vec3::new(0.8464079, -0.97715735, 0.8425598),
                    Vec3::new(-0.28101864, 0.02598773, 0.46137065),
                ],
                Vec3::new(0.6712656, 0.3480506, 0.93770885),
            ),
            (
                [
                    Vec3::new(0.47805548, -0.28128004, 0.62374735),
                    Vec3::new(0.34077358, 0.92482734, 0.96602225),
                    Vec3::new(0.31448275, 1.1558086, 1.0315713),
                ],
                Vec3::new(-1.8765631, 0.13447332, 0.44586277),
            ),
            (
                [
                    Vec3::new(-0.22817826, -0.97689605, -0.90912867),
                    Vec3::new(-0.6155386, -0.54209924, 0.930428),
                    Vec3::new(-0.41317615, -0.7692432, -0.0305821),
                ],
                Vec3::new(-0.119718075, -0.17632675, -0.3654127),
            ),
            (
                [
                    Vec3::new(0.339741, 0.92420363, -0.9440074),
                    Vec3::new(-0.26816607, -0.60012436, -0.5153415),
                    Vec3::new(-0.4965916, -1.1729089, -0.35427624),
                ],
                Vec3::new(-0.1395703, -0.083207764, -0.67361355),
            ),
        ];
        for (tri, q) in cases {
            let (p, feature) = closest_on_triangle(q, tri);
            let (r, label) = triangle_ref(q, tri);
            let want = (q.as_dvec3() - r).length();
            let got = (q.as_dvec3() - p.as_dvec3()).length();
            assert!((got - want).abs() <= TRI_DIST_TOL * 2.0, "{got} vs {want} for {tri:?}, {q:?}");
            assert!(label.is_none_or(|l| l == feature), "{feature:?} vs {label:?}");
        }
    }

    /// Queries past the tip of needles of half-angle 1e-9 in random orientations: both long
    /// edge lines are then within rounding of the query (about 1 in 2500 cases passes both), and
    /// only the corner test keeps the answer at the tip instead of a projection beyond it.
    #[test]
    fn needle_tips() {
        let mut rng = rng(6);
        for _ in 0..20_000 {
            let rot = glam::Quat::from_euler(
                glam::EulerRot::XYZ,
                rng.random_range(0.0..6.3),
                rng.random_range(0.0..6.3),
                rng.random_range(0.0..6.3),
            );
            let tri = [Vec3::ZERO, Vec3::new(1.0, 1e-9, 0.0), Vec3::new(1.0, -1e-9, 0.0)]
                .map(|p| rot * p);
            let q = rot * Vec3::new(-rng.random_range(0.1..1.0), 0.0, 0.0);
            assert_eq!(closest_on_triangle(q, tri), (tri[0], Feature::Vertex(0)), "{tri:?}, {q:?}");
        }
    }

    /// The brute-force answer [`MeshBvh::closest`] must reproduce bit for bit.
    fn brute_force(bvh: &MeshBvh, q: Vec3, max_dist_sq: f32) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for t in 0..bvh.len() as u32 {
            let (point, feature) = closest_on_triangle(q, bvh.triangle(t));
            let dist_sq = (q - point).length_squared();
            if dist_sq <= max_dist_sq && best.is_none_or(|b| dist_sq < b.dist_sq) {
                best = Some(Hit { point, triangle: t, feature, dist_sq });
            }
        }
        best
    }

    fn check_against_brute_force(mesh: &TriMesh, n: usize, seed: u64) {
        let bvh = MeshBvh::build(mesh);
        assert_eq!(bvh.len(), mesh.triangles.len());
        for t in 0..mesh.triangles.len() {
            assert_eq!(bvh.triangle(t as u32), mesh.corners(t));
        }
        let qs = queries(mesh, n, 0.02, true, seed);
        let hits = bvh.closest_many(&qs, f32::INFINITY);
        for (q, hit) in qs.iter().zip(&hits) {
            assert_eq!(*hit, brute_force(&bvh, *q, f32::INFINITY), "query {q:?}");
        }
        // A cap of 0.01²: near queries often have a hit, far ones never.
        let cap = 1e-4;
        let capped = bvh.closest_many(&qs, cap);
        let mut some = 0;
        for ((q, hit), full) in qs.iter().zip(&capped).zip(&hits) {
            let full = full.expect("an unbounded query on a non-empty mesh always hits");
            assert_eq!(*hit, (full.dist_sq <= cap).then_some(full), "capped query {q:?}");
            some += usize::from(hit.is_some());
        }
        assert!(some > n / 10 && some < n, "the cap must both keep and drop hits: {some}/{n}");
    }

    #[test]
    fn bvh_matches_brute_force_on_icosphere() {
        check_against_brute_force(&icosphere(3, 0.4), 2000, 2);
    }

    #[test]
    fn bvh_matches_brute_force_on_spot() {
        check_against_brute_force(&shared_obj("spot.obj"), 2000, 3);
    }

    #[test]
    fn single_triangle_and_empty_meshes() {
        let mesh =
            TriMesh { positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y], triangles: vec![[0, 1, 2]] };
        let bvh = MeshBvh::build(&mesh);
        assert_eq!((bvh.len(), bvh.is_empty()), (1, false));
        let hit = bvh.closest(Vec3::new(0.25, 0.25, 2.0), f32::INFINITY).expect("unbounded hit");
        assert_eq!(
            (hit.point, hit.triangle, hit.feature, hit.dist_sq),
            (Vec3::new(0.25, 0.25, 0.0), 0, Feature::Face, 4.0)
        );
        assert_eq!(bvh.closest(Vec3::new(0.25, 0.25, 2.0), 4.0), Some(hit), "the cap is inclusive");
        assert_eq!(bvh.closest(Vec3::new(0.25, 0.25, 2.0), 3.99), None);
        assert_eq!(bvh.closest(Vec3::new(0.25, 0.25, 0.0), 0.0).map(|h| h.dist_sq), Some(0.0));
        assert_eq!(bvh.closest(Vec3::NAN, f32::INFINITY), None);
        assert_eq!(bvh.closest(Vec3::ZERO, -1.0), None);

        let empty = MeshBvh::build(&TriMesh::default());
        assert!(empty.is_empty());
        assert_eq!(empty.closest(Vec3::ZERO, f32::INFINITY), None);
        assert!(empty.closest_many(&[Vec3::ZERO], f32::INFINITY)[0].is_none());
    }

    #[test]
    fn ties_go_to_the_smallest_triangle_index() {
        // Four copies of one triangle, then a query over its shared corner region: all tie.
        let mut mesh = TriMesh { positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y], triangles: vec![] };
        mesh.triangles = vec![[0, 1, 2], [1, 2, 0], [2, 0, 1], [0, 2, 1]];
        let bvh = MeshBvh::build(&mesh);
        for q in [Vec3::new(0.2, 0.2, 1.0), Vec3::new(-1.0, -1.0, 0.5), Vec3::new(3.0, 0.1, 0.0)] {
            assert_eq!(bvh.closest(q, f32::INFINITY).map(|h| h.triangle), Some(0), "query {q:?}");
        }
    }

    #[test]
    fn closest_many_is_deterministic_across_thread_counts() {
        let mesh = shared_obj("spot.obj");
        let qs = queries(&mesh, 4000, 0.01, true, 4);
        let run = |threads| {
            let pool = ThreadPoolBuilder::new().num_threads(threads).build().expect("a rayon pool");
            pool.install(|| MeshBvh::build(&mesh).closest_many(&qs, f32::INFINITY))
        };
        let one = run(1);
        assert_eq!(one, run(2));
        let bvh = MeshBvh::build(&mesh);
        let sequential: Vec<_> = qs.iter().map(|&q| bvh.closest(q, f32::INFINITY)).collect();
        assert_eq!(one, sequential);
    }

    /// Throughput on spot (and the 69k-triangle Stanford bunny), 1M random points within a
    /// voxel at 256 of the surface, in random order, on 1 and 2 threads. Run with
    /// `cargo test --release -p p2v-core --lib closest::tests::throughput -- --ignored --nocapture`.
    #[test]
    #[ignore = "a measurement, not a check; run in release"]
    fn throughput() {
        for name in ["spot.obj", "stanford-bunny.obj"] {
            let mesh = shared_obj(name);
            let t = std::time::Instant::now();
            let bvh = MeshBvh::build(&mesh);
            let build_ms = t.elapsed().as_secs_f64() * 1e3;
            let qs = queries(&mesh, 1_000_000, 1.0 / 256.0, false, 5);
            for threads in [1, 2] {
                let pool =
                    ThreadPoolBuilder::new().num_threads(threads).build().expect("a rayon pool");
                for (label, cap) in [("unbounded", f32::INFINITY), ("cap 1 voxel", 1.0 / 65536.0)] {
                    let t = std::time::Instant::now();
                    let hits = pool.install(|| bvh.closest_many(&qs, cap));
                    let rate = qs.len() as f64 / t.elapsed().as_secs_f64() / 1e6;
                    let n = hits.iter().flatten().count();
                    println!(
                        "{name} ({} tris, build {build_ms:.1} ms): {label}, {threads} thread(s): \
                         {rate:.2} M queries/s ({n} hits)",
                        bvh.len()
                    );
                }
            }
        }
    }
}
