//! The indexed triangle mesh every stage works on, its validation and clean-up, and its
//! topology counts (boundary and non-manifold edges, components, Euler characteristic).
//!
//! Frame: whatever the positions are in (the input's frame after loading, the unit cube after
//! [`crate::geom::normalize`]). All functions here are `O(T log T)` in the triangle count `T`.

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// An indexed triangle mesh: positions and counter-clockwise (outward) triangles.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub positions: Vec<Vec3>,
    /// Triangles as indices into `positions`.
    pub triangles: Vec<[u32; 3]>,
}

/// One side of an edge of a [`TriMesh`]: slot `slot` of triangle `triangle`, the edge from its
/// corner `slot` to the next, whose higher vertex index is `upper` ([`TriMesh::for_each_edge`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct HalfEdge {
    /// The higher of the edge's two vertex indices.
    pub upper: u32,
    /// The triangle.
    pub triangle: u32,
    /// The triangle's edge: from its corner `slot` to corner `slot + 1` (mod 3).
    pub slot: u8,
}

/// What [`TriMesh::clean`] changed. Best value of every field: 0.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CleanReport {
    /// Vertices removed because another vertex had the exact same position.
    pub welded_vertices: usize,
    /// Triangles dropped for repeating a vertex or having zero area.
    pub degenerate_triangles: usize,
    /// Triangles dropped for using the same three vertices as an earlier one (any order).
    pub duplicate_triangles: usize,
    /// Vertices dropped because no triangle uses them.
    pub unused_vertices: usize,
    /// Whether the whole mesh was flipped because it was closed with inward-facing triangles.
    pub flipped_inside_out: bool,
}

/// Edge-based topology of a mesh. A watertight (closed 2-manifold) mesh has zero boundary and
/// zero non-manifold edges; a consistently oriented one also has zero misoriented edges.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Topology {
    /// Vertices referenced by at least one triangle.
    pub vertices: usize,
    /// Distinct undirected edges.
    pub edges: usize,
    /// Triangles.
    pub triangles: usize,
    /// Edges used by exactly one triangle (holes). Best: 0.
    pub boundary_edges: usize,
    /// Edges used by three or more triangles. Best: 0.
    pub non_manifold_edges: usize,
    /// Two-triangle edges traversed in the same direction by both (inconsistent winding). Best: 0.
    pub misoriented_edges: usize,
    /// Connected components, triangles joined through any shared edge.
    pub components: usize,
    /// Euler characteristic `V - E + F` (2 per closed genus-0 component).
    pub euler: i64,
}

impl Topology {
    /// No boundary and no non-manifold edges.
    pub fn is_watertight(&self) -> bool {
        self.boundary_edges == 0 && self.non_manifold_edges == 0 && self.triangles > 0
    }
}

impl TriMesh {
    /// A mesh from raw arrays, validated: at least one triangle, finite coordinates, indices in
    /// range. Nothing is welded or dropped; see [`TriMesh::clean`].
    pub fn new(positions: Vec<Vec3>, triangles: Vec<[u32; 3]>) -> Result<Self> {
        let mesh = TriMesh { positions, triangles };
        mesh.validate()?;
        Ok(mesh)
    }

    /// Checks the invariants every stage relies on.
    pub fn validate(&self) -> Result<()> {
        if self.triangles.is_empty() {
            return Err(Error::mesh("the mesh has no triangles"));
        }
        if let Some(i) = self.positions.iter().position(|p| !p.is_finite()) {
            return Err(Error::mesh(format!(
                "vertex {i} has a non-finite coordinate ({:?})",
                self.positions[i]
            )));
        }
        let n = self.positions.len() as u64;
        if let Some(t) = self.triangles.iter().position(|t| t.iter().any(|&i| u64::from(i) >= n)) {
            return Err(Error::mesh(format!(
                "triangle {t} has a vertex index out of range ({:?}, {} vertices)",
                self.triangles[t], n
            )));
        }
        Ok(())
    }

    /// Welds vertices with bitwise-equal positions (`-0.0 == 0.0`), drops degenerate
    /// (repeated-index or zero-area) and duplicate triangles and unused vertices, and flips a
    /// closed mesh whose signed volume is negative. Order is kept: first occurrences win.
    ///
    /// Fails when nothing is left. Cost `O(V log V + T log T)`, parallel.
    pub fn clean(self) -> Result<(TriMesh, CleanReport)> {
        let mut report = CleanReport::default();
        // First occurrences by sorting (key, index) pairs: the same result as a hash map
        // filled in order, in parallel.
        let key = |p: Vec3| (p + Vec3::ZERO).to_array().map(f32::to_bits);
        let mut by_position: Vec<([u32; 3], u32)> =
            self.positions.par_iter().enumerate().map(|(i, &p)| (key(p), i as u32)).collect();
        by_position.par_sort_unstable();
        let mut remap = vec![0u32; self.positions.len()];
        let mut unique = 0;
        for group in by_position.chunk_by(|a, b| a.0 == b.0) {
            unique += 1;
            for &(_, i) in group {
                remap[i as usize] = group[0].1;
            }
        }
        report.welded_vertices = self.positions.len() - unique;

        let kept: Vec<Option<[u32; 3]>> = self
            .triangles
            .par_iter()
            .map(|t| {
                let t = t.map(|i| remap[i as usize]);
                let [a, b, c] = t.map(|i| self.positions[i as usize].as_dvec3());
                let repeats = t[0] == t[1] || t[1] == t[2] || t[0] == t[2];
                (!repeats && (b - a).cross(c - a).length_squared() != 0.0).then_some(t)
            })
            .collect();
        report.degenerate_triangles = kept.iter().filter(|t| t.is_none()).count();
        let mut by_corners: Vec<([u32; 3], u32)> = kept
            .par_iter()
            .enumerate()
            .filter_map(|(i, t)| {
                let mut sorted = (*t)?;
                sorted.sort_unstable();
                Some((sorted, i as u32))
            })
            .collect();
        by_corners.par_sort_unstable();
        let mut duplicate = vec![false; kept.len()];
        for group in by_corners.chunk_by(|a, b| a.0 == b.0) {
            for &(_, i) in &group[1..] {
                duplicate[i as usize] = true;
            }
        }
        report.duplicate_triangles = duplicate.iter().filter(|&&d| d).count();
        let mut triangles: Vec<[u32; 3]> =
            kept.iter().zip(&duplicate).filter_map(|(t, &d)| t.filter(|_| !d)).collect();
        if triangles.is_empty() {
            return Err(Error::mesh("the mesh has no non-degenerate triangles"));
        }

        let mut new_index = vec![u32::MAX; self.positions.len()];
        let mut positions = Vec::with_capacity(unique);
        for t in &mut triangles {
            for i in t.iter_mut() {
                if new_index[*i as usize] == u32::MAX {
                    new_index[*i as usize] = positions.len() as u32;
                    positions.push(self.positions[*i as usize]);
                }
                *i = new_index[*i as usize];
            }
        }
        report.unused_vertices = unique - positions.len();
        let mut mesh = TriMesh { positions, triangles };
        let topo = mesh.topology();
        if topo.is_watertight() && topo.misoriented_edges == 0 && mesh.signed_volume() < 0.0 {
            for t in &mut mesh.triangles {
                t.swap(1, 2);
            }
            report.flipped_inside_out = true;
        }
        Ok((mesh, report))
    }

    /// The axis-aligned bounds `(min, max)` of the vertices used by triangles.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        for t in &self.triangles {
            for &i in t {
                let p = self.positions[i as usize];
                lo = lo.min(p);
                hi = hi.max(p);
            }
        }
        (lo, hi)
    }

    /// The corners of triangle `t`.
    #[inline]
    pub fn corners(&self, t: usize) -> [Vec3; 3] {
        self.triangles[t].map(|i| self.positions[i as usize])
    }

    /// Total surface area, in squared units of the mesh's frame.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.corners(t).map(Vec3::as_dvec3);
                0.5 * (b - a).cross(c - a).length()
            })
            .sum()
    }

    /// Signed enclosed volume (positive for a closed mesh with outward triangles).
    pub fn signed_volume(&self) -> f64 {
        let (lo, hi) = self.bounds();
        let o = (0.5 * (lo + hi)).as_dvec3();
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c]: [DVec3; 3] = self.corners(t).map(|p| p.as_dvec3() - o);
                a.dot(b.cross(c)) / 6.0
            })
            .sum()
    }

    /// Calls `f` once per undirected edge with its half-edges, in triangle order (then slot).
    /// Cost `O(T + V)`: half-edges are bucketed by their lower vertex (a counting sort) and only
    /// each vertex's few are sorted, which on a decoded mesh of millions of triangles is several
    /// times faster than sorting them all.
    pub fn for_each_edge(&self, mut f: impl FnMut(&[HalfEdge])) {
        let lower = |t: &[u32; 3], e: usize| t[e].min(t[(e + 1) % 3]);
        let mut start = vec![0u32; self.positions.len() + 1];
        for t in &self.triangles {
            for e in 0..3 {
                start[lower(t, e) as usize + 1] += 1;
            }
        }
        for v in 1..start.len() {
            start[v] += start[v - 1];
        }
        let empty = HalfEdge { upper: 0, triangle: 0, slot: 0 };
        let mut half = vec![empty; 3 * self.triangles.len()];
        let mut next = start.clone();
        for (ti, t) in self.triangles.iter().enumerate() {
            for e in 0..3 {
                let i = &mut next[lower(t, e) as usize];
                let upper = t[e].max(t[(e + 1) % 3]);
                half[*i as usize] = HalfEdge { upper, triangle: ti as u32, slot: e as u8 };
                *i += 1;
            }
        }
        for w in start.windows(2) {
            let bucket = &mut half[w[0] as usize..w[1] as usize];
            bucket.sort_unstable();
            for edge in bucket.chunk_by(|x, y| x.upper == y.upper) {
                f(edge);
            }
        }
    }

    /// Edge-based topology counts. Cost `O(T + V)` ([`for_each_edge`](Self::for_each_edge)).
    pub fn topology(&self) -> Topology {
        let mut topo = Topology { triangles: self.triangles.len(), ..Topology::default() };
        let mut uf = UnionFind::new(self.triangles.len());
        // A half-edge runs from its lower vertex to its upper one, or back.
        let forward =
            |h: &HalfEdge| self.triangles[h.triangle as usize][usize::from(h.slot)] != h.upper;
        self.for_each_edge(|edge| {
            topo.edges += 1;
            match edge.len() {
                1 => topo.boundary_edges += 1,
                2 if forward(&edge[0]) == forward(&edge[1]) => topo.misoriented_edges += 1,
                2 => {}
                _ => topo.non_manifold_edges += 1,
            }
            for h in &edge[1..] {
                uf.union(edge[0].triangle, h.triangle);
            }
        });
        let mut used = vec![false; self.positions.len()];
        for t in &self.triangles {
            for &i in t {
                used[i as usize] = true;
            }
        }
        topo.vertices = used.iter().filter(|&&u| u).count();
        topo.components = (0..self.triangles.len() as u32).filter(|&t| uf.find(t) == t).count();
        topo.euler = topo.vertices as i64 - topo.edges as i64 + topo.triangles as i64;
        topo
    }

    /// A copy with every position mapped by `f`.
    pub fn map_positions(&self, f: impl Fn(Vec3) -> Vec3) -> TriMesh {
        TriMesh {
            positions: self.positions.iter().map(|&p| f(p)).collect(),
            triangles: self.triangles.clone(),
        }
    }
}

/// Disjoint sets with path halving and union by index (deterministic roots).
pub(crate) struct UnionFind(Vec<u32>);

impl UnionFind {
    pub(crate) fn new(n: usize) -> Self {
        UnionFind((0..n as u32).collect())
    }

    pub(crate) fn find(&mut self, mut x: u32) -> u32 {
        while self.0[x as usize] != x {
            let up = self.0[self.0[x as usize] as usize];
            self.0[x as usize] = up;
            x = up;
        }
        x
    }

    pub(crate) fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.0[hi as usize] = lo;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit cube as 12 outward triangles over 8 vertices.
    pub(crate) fn cube() -> TriMesh {
        let positions = (0..8)
            .map(|i| Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32))
            .collect();
        let quads =
            [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        let triangles =
            quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        TriMesh { positions, triangles }
    }

    #[test]
    fn cube_topology_is_closed_genus_zero() {
        let topo = cube().topology();
        assert!(topo.is_watertight());
        assert_eq!((topo.misoriented_edges, topo.components, topo.euler), (0, 1, 2));
        assert!((cube().signed_volume() - 1.0).abs() < 1e-12);
    }

    /// Random triangles over a few vertices (open, non-manifold and misoriented edges, several
    /// components) against counts taken edge by edge from a map and components by search.
    #[test]
    fn topology_matches_a_brute_force_count() {
        use rand::{Rng, SeedableRng};
        use std::collections::BTreeMap;
        /// A half-edge's direction and triangle.
        type Side = (bool, usize);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        for n in [4u32, 12, 40] {
            let triangles: Vec<[u32; 3]> = (0..2 * n)
                .map(|_| {
                    loop {
                        let t = [0; 3].map(|_| rng.random_range(0..n));
                        if t[0] != t[1] && t[1] != t[2] && t[0] != t[2] {
                            break t;
                        }
                    }
                })
                .collect();
            let mesh = TriMesh { positions: vec![Vec3::ZERO; n as usize + 2], triangles };
            let mut edges: BTreeMap<(u32, u32), Vec<Side>> = BTreeMap::new();
            for (ti, t) in mesh.triangles.iter().enumerate() {
                for e in 0..3 {
                    let (a, b) = (t[e], t[(e + 1) % 3]);
                    edges.entry((a.min(b), a.max(b))).or_default().push((a < b, ti));
                }
            }
            let mut seen = vec![false; mesh.triangles.len()];
            let mut components = 0;
            for first in 0..mesh.triangles.len() {
                if seen[first] {
                    continue;
                }
                components += 1;
                let mut stack = vec![first];
                seen[first] = true;
                while let Some(t) = stack.pop() {
                    for side in edges.values().filter(|s| s.iter().any(|h| h.1 == t)) {
                        for &(_, u) in side {
                            if !std::mem::replace(&mut seen[u], true) {
                                stack.push(u);
                            }
                        }
                    }
                }
            }
            let count = |f: fn(&[Side]) -> bool| edges.values().filter(|s| f(s)).count();
            let topo = mesh.topology();
            assert_eq!(topo.edges, edges.len());
            assert_eq!(topo.boundary_edges, count(|s| s.len() == 1));
            assert_eq!(topo.non_manifold_edges, count(|s| s.len() > 2));
            assert_eq!(topo.misoriented_edges, count(|s| s.len() == 2 && s[0].0 == s[1].0));
            assert_eq!(topo.components, components);
            assert_eq!(
                topo.vertices,
                mesh.triangles.iter().flatten().collect::<std::collections::BTreeSet<_>>().len()
            );
        }
    }

    #[test]
    fn clean_welds_drops_and_flips() {
        let mut m = cube();
        // An unwelded copy of vertex 0, a degenerate and a duplicate triangle.
        m.positions.push(m.positions[0]);
        m.triangles[0][0] = 8;
        m.triangles.push([1, 1, 2]);
        m.triangles.push([3, 0, 2]);
        for t in &mut m.triangles {
            t.swap(1, 2);
        }
        let (clean, report) = m.clean().expect("clean cube");
        assert_eq!(report.welded_vertices, 1);
        assert_eq!(report.degenerate_triangles, 1);
        assert_eq!(report.duplicate_triangles, 1);
        assert!(report.flipped_inside_out);
        assert_eq!(clean.triangles.len(), 12);
        assert!(clean.signed_volume() > 0.0);
    }

    #[test]
    fn validation_rejects_bad_input() {
        assert!(TriMesh::new(vec![Vec3::ZERO; 3], vec![]).is_err());
        assert!(TriMesh::new(vec![Vec3::ZERO; 3], vec![[0, 1, 3]]).is_err());
        assert!(TriMesh::new(vec![Vec3::ZERO, Vec3::X, Vec3::NAN], vec![[0, 1, 2]]).is_err());
    }
}
