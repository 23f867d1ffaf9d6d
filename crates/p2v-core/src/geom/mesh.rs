//! The indexed triangle mesh every stage works on, its validation and clean-up, and its
//! topology counts (boundary and non-manifold edges, components, Euler characteristic).
//!
//! Frame: whatever the positions are in (the input's frame after loading, the unit cube after
//! [`crate::geom::normalize`]). All functions here are `O(T log T)` in the triangle count `T`.

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geom::grid::{floor_i64, group_by_bucket};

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

impl HalfEdge {
    /// Whether the triangle runs this edge from its lower vertex to its upper one: two
    /// half-edges of an edge run it in opposite directions where their triangles agree on
    /// their orientation.
    pub fn runs_up(&self, mesh: &TriMesh) -> bool {
        mesh.triangles[self.triangle as usize][usize::from(self.slot)] != self.upper
    }
}

/// How [`TriMesh::clean_with`] cleans.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CleanOptions {
    /// Vertices closer than this fraction of the bounding-box diagonal are welded, besides
    /// those with bitwise-equal positions; 0 welds only the latter. Must be finite, in `[0, 1)`.
    pub weld_tolerance: f64,
}

impl CleanOptions {
    /// The default [`CleanOptions::weld_tolerance`]: 1e-7 of the diagonal.
    ///
    /// CAD exporters write the corner of two faces from two computations in double precision,
    /// rounded to `f32`: the copies differ by float noise, `-2.7e-16` against `0.0` near zero,
    /// or a unit in the last place of the coordinate (`2^-23`, 1.2e-7 of it) elsewhere. On the
    /// corpus's CAD parts (angle_block, idler_riser, octagonal_pocket) every such pair lies
    /// within 1e-9 of the diagonal, and 1e-7 also catches a last-place split of coordinates up
    /// to 0.8 diagonals from the corner. Real features are far larger: no mesh of
    /// `tests/data` has two vertices within 1e-7 (at 1e-6 cycloidal.ply and boolean.glb weld
    /// one vertex each, at 1e-5 counter.unitsmm.STL 95), and a voxel at the finest resolution
    /// (2048) spans 2.8e-4 of the diagonal.
    pub const DEFAULT_WELD_TOLERANCE: f64 = 1e-7;

    /// Only bitwise-equal positions are welded (`-0.0 == 0.0`).
    pub const EXACT: CleanOptions = CleanOptions { weld_tolerance: 0.0 };

    /// Checks the tolerance.
    pub fn validate(&self) -> Result<()> {
        if !(0.0..1.0).contains(&self.weld_tolerance) {
            return Err(Error::options(format!(
                "weld tolerance {} is not in [0, 1) (a fraction of the bounding-box diagonal)",
                self.weld_tolerance
            )));
        }
        Ok(())
    }
}

impl Default for CleanOptions {
    fn default() -> Self {
        CleanOptions { weld_tolerance: CleanOptions::DEFAULT_WELD_TOLERANCE }
    }
}

/// What [`TriMesh::clean`] changed (best value of every count: 0), and the clean mesh's
/// topology.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CleanReport {
    /// Vertices removed because another vertex had the exact same position.
    pub welded_vertices: usize,
    /// Vertices removed because another vertex lay within the weld tolerance
    /// ([`CleanOptions::weld_tolerance`]) without the same position.
    pub welded_near_vertices: usize,
    /// Triangles dropped for repeating a vertex or having zero area.
    pub degenerate_triangles: usize,
    /// Triangles dropped for using the same three vertices as an earlier one (any order).
    pub duplicate_triangles: usize,
    /// Vertices dropped because no triangle uses them.
    pub unused_vertices: usize,
    /// Whether the whole mesh was flipped because it was closed with inward-facing triangles.
    pub flipped_inside_out: bool,
    /// The clean mesh's [`TriMesh::topology`], which decided the flip (a flip of every
    /// triangle leaves it as it was): kept so that what reads it next
    /// ([`crate::encode::policy::choose_sign`]) does not count every edge again.
    pub topology: Topology,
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

    /// [`TriMesh::clean_with`] the default options: vertices within 1e-7 of the bounding-box
    /// diagonal are welded ([`CleanOptions::DEFAULT_WELD_TOLERANCE`]).
    pub fn clean(self) -> Result<(TriMesh, CleanReport)> {
        self.clean_with(&CleanOptions::default())
    }

    /// Welds vertices with bitwise-equal positions (`-0.0 == 0.0`) and vertices within
    /// `opts.weld_tolerance` of the bounding-box diagonal of each other, drops degenerate
    /// (repeated-index or zero-area) and duplicate triangles and unused vertices, and flips a
    /// closed mesh whose signed volume is negative. Order is kept: first occurrences win, and
    /// a welded vertex takes the position of the first vertex of its cluster (so a mesh with
    /// nothing to weld keeps its positions bit for bit).
    ///
    /// Fails when nothing is left or the options are invalid. Cost `O(V log V + T log T)`,
    /// parallel.
    pub fn clean_with(self, opts: &CleanOptions) -> Result<(TriMesh, CleanReport)> {
        opts.validate()?;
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
        let (lo, hi) = self.bounds();
        let eps = opts.weld_tolerance * (hi - lo).as_dvec3().length();
        if eps > 0.0 {
            let firsts: Vec<u32> =
                by_position.chunk_by(|a, b| a.0 == b.0).map(|g| g[0].1).collect();
            let near = weld_near(&self.positions, firsts, lo, eps, (hi - lo).as_dvec3().length());
            for r in remap.iter_mut() {
                *r = near[*r as usize];
            }
            let merged = near.iter().enumerate().filter(|&(i, &to)| i as u32 != to).count();
            report.welded_near_vertices = merged;
            unique -= merged;
        }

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
        let duplicate = repeated_corners(&kept, self.positions.len());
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
        // Both passes are serial; the volume is wanted only for a closed mesh, but costs no
        // time beside the topology.
        let (topo, volume) = rayon::join(|| mesh.topology(), || mesh.signed_volume());
        if topo.is_watertight() && topo.misoriented_edges == 0 && volume < 0.0 {
            for t in &mut mesh.triangles {
                t.swap(1, 2);
            }
            report.flipped_inside_out = true;
        }
        report.topology = topo;
        Ok((mesh, report))
    }

    /// The axis-aligned bounds `(min, max)` of the vertices used by triangles (finite, as
    /// [`TriMesh::validate`] requires). A zero bound is `+0`, so that the result is the same
    /// in any order of the corners. Cost `O(T)`, in parallel: a triangle's box at a time, not
    /// one chain of comparisons through every corner.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        let (lo, hi) = self
            .triangles
            .par_iter()
            .map(|&[i, j, k]| {
                let p = |v: u32| self.positions[v as usize];
                let (a, b, c) = (p(i), p(j), p(k));
                (a.min(b).min(c), a.max(b).max(c))
            })
            .reduce(
                || (Vec3::INFINITY, Vec3::NEG_INFINITY),
                |(lo, hi), (l, h)| (lo.min(l), hi.max(h)),
            );
        (lo + 0.0, hi + 0.0)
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
        self.for_each_edge(|edge| {
            topo.edges += 1;
            match edge.len() {
                1 => topo.boundary_edges += 1,
                2 if edge[0].runs_up(self) == edge[1].runs_up(self) => topo.misoriented_edges += 1,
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

/// Which of `triangles` (`None`: dropped) have the corners of an earlier one, in any order.
///
/// Bucketed by their lowest vertex (a counting sort over the `vertices`), so that only
/// triangles that share it are compared: each with the earlier ones of its bucket, or, in a
/// bucket of more than [`SCAN_BUCKET`] (a fan), by sorting the bucket. `O(T + V)` where
/// vertices meet few triangles, as a sort of every triangle's corners would be `O(T log T)`.
fn repeated_corners(triangles: &[Option<[u32; 3]>], vertices: usize) -> Vec<bool> {
    let sorted: Vec<Option<[u32; 3]>> = triangles
        .par_iter()
        .map(|t| {
            t.map(|mut t| {
                t.sort_unstable();
                t
            })
        })
        .collect();
    let (start, mut order) = group_by_bucket(
        vertices,
        sorted.iter().enumerate().filter_map(|(i, t)| t.map(|t| (t[0] as usize, i as u32))),
    );
    let corners = |i: u32| sorted[i as usize].unwrap_or_default();
    let mut repeated = vec![false; triangles.len()];
    for w in start.windows(2) {
        let bucket = &mut order[w[0] as usize..w[1] as usize];
        if bucket.len() <= SCAN_BUCKET {
            for a in 1..bucket.len() {
                let i = bucket[a];
                repeated[i as usize] = bucket[..a].iter().any(|&j| corners(j) == corners(i));
            }
        } else {
            bucket.sort_unstable_by_key(|&i| (corners(i), i));
            for group in bucket.chunk_by(|&i, &j| corners(i) == corners(j)) {
                for &i in &group[1..] {
                    repeated[i as usize] = true;
                }
            }
        }
    }
    repeated
}

/// The most triangles of one lowest vertex that [`repeated_corners`] compares pairwise.
const SCAN_BUCKET: usize = 16;

/// For each vertex of `firsts` (one per distinct position), the vertex it is welded to: the
/// first (lowest-index) vertex of `firsts` within `eps` of it that is not itself welded to an
/// earlier one, or itself. Entries of other vertices are left as their own index.
///
/// Grid hashing made deterministic: the vertices are sorted by their cell, each finds its
/// candidates in the cells that its ball of radius `eps` reaches (in parallel), and the choice
/// runs in index order, so the result depends on neither the thread count nor any hash order.
/// Welding to a cluster's first vertex, never through a chain of welds, keeps every vertex
/// within `eps` of where it was. The cell side changes only the cost: up to
/// [`WELD_CELL_SIDE`]` · eps`, so that most balls stay in their own cell, and no more than the
/// mean vertex spacing (about `diagonal / √V` on a surface), so that a cell holds few vertices
/// even for a tolerance of the order of that spacing. Cost `O(V log V)` while a ball holds
/// few vertices.
fn weld_near(positions: &[Vec3], firsts: Vec<u32>, lo: Vec3, eps: f64, diagonal: f64) -> Vec<u32> {
    let spacing = diagonal / (firsts.len().max(1) as f64).sqrt();
    let side = eps * (spacing / eps).clamp(1.0, WELD_CELL_SIDE);
    // Cells count from the corner `lo`, so that a part far from the origin keeps small cell
    // numbers; unused vertices far outside saturate, and the distance test still decides.
    let cell = |d: DVec3| (d / side).to_array().map(floor_i64);
    let offset = |i: u32| positions[i as usize].as_dvec3() - lo.as_dvec3();
    let mut by_cell: Vec<([i64; 3], u32)> =
        firsts.par_iter().map(|&i| (cell(offset(i)), i)).collect();
    by_cell.par_sort_unstable();
    let mut runs = Vec::new();
    let mut start = 0;
    for run in by_cell.chunk_by(|a, b| a.0 == b.0) {
        runs.push(start..start + run.len());
        start += run.len();
    }
    // The ball's cells, widened past the rounding of the offsets (relative to their size) and
    // of the distance: the distance test decides.
    let reach = |d: DVec3| DVec3::splat(eps * (1.0 + 1e-6)) + 4.0 * f64::EPSILON * d.abs();
    let mut near: Vec<(u32, Vec<u32>)> = runs
        .par_iter()
        .flat_map_iter(|run| {
            let own = &by_cell[run.clone()];
            let by_cell = &by_cell;
            own.iter().filter_map(move |&(c, i)| {
                let p = positions[i as usize].as_dvec3();
                let is_near = |&&(_, j): &&([i64; 3], u32)| {
                    j < i && positions[j as usize].as_dvec3().distance(p) <= eps
                };
                let d = offset(i);
                let (first, last) = (cell(d - reach(d)), cell(d + reach(d)));
                let mut found: Vec<u32> = if first == c && last == c {
                    // Most vertices: the ball stays in the cell, a run of `by_cell`.
                    own.iter().filter(is_near).map(|e| e.1).collect()
                } else {
                    // Cells `(x, y, first z..=last z)` are consecutive in `by_cell`: one
                    // search per `(x, y)`.
                    let mut found = Vec::new();
                    for x in first[0]..=last[0] {
                        for y in first[1]..=last[1] {
                            let from = by_cell.partition_point(|e| e.0 < [x, y, first[2]]);
                            let row = by_cell[from..].iter().take_while(|e| e.0 <= [x, y, last[2]]);
                            found.extend(row.filter(is_near).map(|e| e.1));
                        }
                    }
                    found
                };
                found.sort_unstable();
                (!found.is_empty()).then_some((i, found))
            })
        })
        .collect();
    near.sort_unstable_by_key(|e| e.0);
    let mut to: Vec<u32> = (0..positions.len() as u32).collect();
    for (i, candidates) in near {
        if let Some(&j) = candidates.iter().find(|&&j| to[j as usize] == j) {
            to[i as usize] = j;
        }
    }
    to
}

/// The widest side of [`weld_near`]'s cells, in tolerances: wide enough that the ball around
/// most vertices stays in their own cell (a share of about `(1 - 2 / side)³`, 82 % at 32).
const WELD_CELL_SIDE: f64 = 32.0;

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
        assert_eq!(report.topology, clean.topology(), "counted before the flip, the same after");
    }

    #[test]
    fn float_noise_welds_and_closes_but_features_stay() {
        let mut m = cube();
        // Vertex 0 again, as a CAD exporter writes it for a second face: float noise away.
        m.positions.push(Vec3::new(-2.7e-16, 0.0, f32::from_bits(1)));
        m.triangles[0][0] = 8;
        let (exact, report) = m.clone().clean_with(&CleanOptions::EXACT).expect("exact");
        assert_eq!(report.welded_near_vertices, 0);
        assert!(!exact.topology().is_watertight());
        let (clean, report) = m.clone().clean().expect("tolerant");
        assert_eq!((report.welded_vertices, report.welded_near_vertices), (0, 1));
        assert!(clean.topology().is_watertight());
        assert_eq!(clean.positions[0], Vec3::ZERO, "the first vertex keeps its position");

        // A feature 1e-5 of the diagonal wide is real: nothing welds at the default.
        let mut m = cube();
        m.positions.push(Vec3::new(1e-5, 0.0, 0.0));
        m.triangles[0][0] = 8;
        let (_, report) = m.clean().expect("feature");
        assert_eq!(report.welded_near_vertices, 0);
        let bad = CleanOptions { weld_tolerance: f64::NAN };
        assert_eq!(
            cube().clean_with(&bad).expect_err("NaN").kind(),
            crate::ErrorKind::InvalidOptions
        );
    }

    /// The bounds are the extremes of the used corners, whatever the thread count, with
    /// `+0` for a zero bound however the zeros are signed.
    #[test]
    fn bounds_are_the_used_corners_extremes_in_any_order() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let mut positions: Vec<Vec3> = (0..5000)
            .map(|_| Vec3::new(0.0, 0.0, 0.0).map(|_| rng.random_range(-8..=8) as f32 * 0.25))
            .collect();
        // Zeros of both signs on the lower bound of x, the upper of y; z reaches past them.
        for (k, p) in positions.iter_mut().enumerate() {
            let zero = if k % 2 == 0 { 0.0 } else { -0.0 };
            p.x = p.x.abs().max(0.25) * f32::from(k % 3 != 0);
            if p.x == 0.0 {
                p.x = zero;
            }
            p.y = -p.y.abs();
            if p.y == 0.0 {
                p.y = -zero;
            }
        }
        // An unused vertex far outside.
        positions.push(Vec3::splat(100.0));
        let used = positions.len() as u32 - 1;
        let triangles: Vec<[u32; 3]> =
            (0..20_000).map(|_| [0; 3].map(|_| rng.random_range(0..used))).collect();
        let mesh = TriMesh { positions, triangles };
        let corners = mesh.triangles.iter().flatten().map(|&i| mesh.positions[i as usize]);
        let lo = corners.clone().fold(Vec3::INFINITY, |a, p| a.min(p));
        let hi = corners.fold(Vec3::NEG_INFINITY, |a, p| a.max(p));
        let want = (lo + 0.0, hi + 0.0);
        assert_eq!((want.0.x.to_bits(), want.1.y.to_bits()), (0, 0));
        assert!(want.1.x < 100.0 && want.0.z < 0.0 && want.1.z > 0.0);
        for threads in [1, 2, 5] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
            let got = pool.install(|| mesh.bounds());
            let bits = |v: Vec3| v.to_array().map(f32::to_bits);
            assert_eq!((bits(got.0), bits(got.1)), (bits(want.0), bits(want.1)), "{threads}");
        }
    }

    /// Duplicates are the triangles whose corners, in any order, an earlier triangle has:
    /// against a scan of all earlier ones, on random triangles over few vertices (many
    /// repeats, buckets both short and past the pairwise limit, a fan of 200) with gaps.
    #[test]
    fn repeated_corners_are_the_earlier_triangles_corners() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        let vertices = 40;
        let mut triangles: Vec<Option<[u32; 3]>> = (0..3000)
            .map(|k| {
                let hub = if k % 3 == 0 { 0 } else { rng.random_range(0..vertices) };
                let t = [hub, rng.random_range(0..vertices), rng.random_range(0..vertices)];
                (k % 11 != 0).then_some(t)
            })
            .collect();
        triangles.push(None);
        let key = |t: [u32; 3]| {
            let mut t = t;
            t.sort_unstable();
            t
        };
        let want: Vec<bool> = (0..triangles.len())
            .map(|i| {
                triangles[i]
                    .is_some_and(|t| triangles[..i].iter().flatten().any(|&u| key(u) == key(t)))
            })
            .collect();
        let buckets = |v: u32| triangles.iter().flatten().filter(|t| key(**t)[0] == v).count();
        assert!(buckets(0) > 200 && (1..vertices).any(|v| buckets(v) <= SCAN_BUCKET));
        assert!(want.iter().filter(|&&d| d).count() > 300);
        assert_eq!(repeated_corners(&triangles, vertices as usize), want);
    }

    /// The grid weld against the rule it implements, checked pair by pair: in index order, a
    /// vertex joins the first earlier vertex within the tolerance that joined no other; and
    /// the result is the same on one thread as on four.
    #[test]
    fn tolerant_weld_matches_a_brute_force_greedy_and_ignores_threads() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let eps = 0.01;
        let positions: Vec<Vec3> = (0..3000)
            .map(|_| {
                // Clusters on a coarse lattice, jittered across cell borders; along x the
                // lattice spans several cells of the weld.
                let mut base =
                    Vec3::new(0.0, 0.0, 0.0).map(|_| rng.random_range(0..6) as f32 * 0.013);
                base.x = rng.random_range(0..80) as f32 * 0.013;
                base + Vec3::new(0.0, 0.0, 0.0).map(|_| rng.random_range(-0.006..0.006))
            })
            .collect();
        let firsts: Vec<u32> = (0..positions.len() as u32).collect();
        let mut want: Vec<u32> = firsts.clone();
        for i in 0..positions.len() {
            let p = positions[i].as_dvec3();
            let near =
                (0..i).find(|&j| want[j] == j as u32 && positions[j].as_dvec3().distance(p) <= eps);
            if let Some(j) = near {
                want[i] = j as u32;
            }
        }
        assert!(want.iter().enumerate().filter(|&(i, &w)| i as u32 != w).count() > 100);
        let lo = Vec3::splat(-0.006);
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
        let four = rayon::ThreadPoolBuilder::new().num_threads(4).build().expect("pool");
        let weld = |diagonal| weld_near(&positions, firsts.clone(), lo, eps, diagonal);
        // Cells of about two tolerances (the spacing of 3,000 vertices on the diagonal 1.05),
        // and of 32 (a diagonal as if the vertices were sparse): both search other cells.
        for diagonal in [1.05, 1e4] {
            assert_eq!(one.install(|| weld(diagonal)), want);
            assert_eq!(four.install(|| weld(diagonal)), want);
        }
    }

    #[test]
    fn validation_rejects_bad_input() {
        assert!(TriMesh::new(vec![Vec3::ZERO; 3], vec![]).is_err());
        assert!(TriMesh::new(vec![Vec3::ZERO; 3], vec![[0, 1, 3]]).is_err());
        assert!(TriMesh::new(vec![Vec3::ZERO, Vec3::X, Vec3::NAN], vec![[0, 1, 2]]).is_err());
    }
}
