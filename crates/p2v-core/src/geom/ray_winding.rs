//! Exact winding numbers of a closed, consistently oriented mesh, by signed ray crossings.
//!
//! Where every edge has two triangles that run it in opposite directions (a closed, oriented
//! surface: a [`crate::geom::mesh::Topology`] without boundary, non-manifold or misoriented
//! edges), the winding number at `q` is the signed count of the triangles that the ray from `q`
//! towards `+z` passes through: +1 for a triangle whose normal points up, −1 for one whose
//! normal points down. It is an integer (2 where two closed parts overlap), the same as the
//! generalized winding number of [`crate::geom::winding`] away from the surface, without its
//! far-field approximation and without a tree to build.
//!
//! **Exact.** The tests are Shewchuk's orientation predicates (`robust`) on the mesh's `f32`
//! coordinates. A ray through an edge or a vertex of the projection is settled by moving `q`
//! by an infinitesimal `(ε, ε²)` in `x, y` (simulation of simplicity): the two triangles of an
//! edge run it in opposite directions, so the moved point lies inside exactly one of them where
//! both project to the same side, and in both or neither across a fold of the projection, where
//! their signs cancel. Vertical triangles have no area in the projection: the moved ray misses
//! them. A point on a triangle's plane counts as above it, and a point on the surface itself
//! has winding number 1/2, the mean of its two sides: it is neither clearly inside nor clearly
//! outside, which the thresholds above 1/2 of [`crate::encode::overlap`] rely on.
//!
//! Cost: the triangles are bucketed by the cells of a uniform grid over the mesh's `x, y`
//! bounds that their boxes overlap, `O(T)` to build, coarser where long triangles would put
//! more than [`ENTRY_BUDGET`] entries a triangle; a query reads the triangles of one cell. On
//! igea (268,686 triangles, 367² cells, 5.8 entries a triangle) the build takes 14–18 ms on
//! the 2-core machine, where the winding tree's takes 80–110 ms.

use glam::Vec3;
use rayon::prelude::*;
use robust::{Coord, Coord3D};

use crate::geom::grid::floor_index;
use crate::geom::mesh::TriMesh;
use crate::geom::winding::WindingNumber;

/// Entries (triangle, cell) a triangle may take on average before the grid is made coarser.
pub const ENTRY_BUDGET: u64 = 8;

/// A closed, consistently oriented mesh prepared for ray-crossing winding numbers.
pub struct RayWinding<'a> {
    mesh: &'a TriMesh,
    /// The mesh's `x, y` bounds, and cells per unit length, per axis.
    lo: [f64; 2],
    hi: [f64; 2],
    scale: [f64; 2],
    /// Cells per axis.
    cells: usize,
    /// The triangles of cell `(i, j)`: `list[start[c]..start[c + 1]]`, `c = i · cells + j`.
    start: Vec<u32>,
    list: Vec<u32>,
}

impl<'a> RayWinding<'a> {
    /// Buckets the triangles of `mesh`, which must be closed and consistently oriented (else
    /// the counts are not winding numbers).
    pub fn new(mesh: &'a TriMesh) -> RayWinding<'a> {
        let (lo3, hi3) = mesh.bounds();
        let (lo, hi) = ([f64::from(lo3.x), f64::from(lo3.y)], [f64::from(hi3.x), f64::from(hi3.y)]);
        let n = mesh.triangles.len();
        // About two cells per triangle on a mesh of even triangles.
        let mut cells = ((n as f64 / 2.0).sqrt().ceil() as usize).clamp(1, 1024);
        loop {
            let scale = std::array::from_fn(|a| {
                let extent = hi[a] - lo[a];
                if extent > 0.0 { cells as f64 / extent } else { 0.0 }
            });
            let grid = RayWinding { mesh, lo, hi, scale, cells, start: vec![], list: vec![] };
            let spans: Vec<[usize; 4]> = (0..n).into_par_iter().map(|t| grid.span(t)).collect();
            let total: u64 =
                spans.iter().map(|s| ((s[1] - s[0] + 1) * (s[3] - s[2] + 1)) as u64).sum();
            if cells > 1 && total > ENTRY_BUDGET * n as u64 + (cells * cells) as u64 {
                cells /= 2;
                continue;
            }
            return grid.filled(&spans);
        }
    }

    /// The cell of coordinate `x` along axis `a`: monotone in `x`, so a point in a triangle's
    /// box lies in a cell of the box's span.
    fn cell(&self, x: f64, a: usize) -> usize {
        floor_index((x - self.lo[a]) * self.scale[a], self.cells as u32 - 1) as usize
    }

    /// The cells `[x0, x1] × [y0, y1]` that the box of triangle `t` overlaps.
    fn span(&self, t: usize) -> [usize; 4] {
        let p = self.mesh.corners(t);
        let (lo, hi) = (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]));
        [
            self.cell(f64::from(lo.x), 0),
            self.cell(f64::from(hi.x), 0),
            self.cell(f64::from(lo.y), 1),
            self.cell(f64::from(hi.y), 1),
        ]
    }

    /// The grid with its cells' triangle lists, in triangle order (a counting sort).
    fn filled(mut self, spans: &[[usize; 4]]) -> Self {
        let cells = self.cells;
        let mut start = vec![0u32; cells * cells + 1];
        for s in spans {
            for i in s[0]..=s[1] {
                for j in s[2]..=s[3] {
                    start[i * cells + j + 1] += 1;
                }
            }
        }
        for c in 0..cells * cells {
            start[c + 1] += start[c];
        }
        let mut next = start.clone();
        let mut list = vec![0u32; start[cells * cells] as usize];
        for (t, s) in spans.iter().enumerate() {
            for i in s[0]..=s[1] {
                for j in s[2]..=s[3] {
                    let at = &mut next[i * cells + j];
                    list[*at as usize] = t as u32;
                    *at += 1;
                }
            }
        }
        self.start = start;
        self.list = list;
        self
    }
}

impl WindingNumber for RayWinding<'_> {
    /// An integer, 0 outside the mesh's `x, y` bounds; 1/2 on the surface.
    fn winding_number(&self, q: Vec3) -> f64 {
        let (x, y) = (f64::from(q.x), f64::from(q.y));
        // Also false for NaN. On the upper bound the moved point is past every triangle.
        if !(x >= self.lo[0] && x <= self.hi[0] && y >= self.lo[1] && y <= self.hi[1]) {
            return 0.0;
        }
        let c = self.cell(x, 0) * self.cells + self.cell(y, 1);
        let tris = &self.list[self.start[c] as usize..self.start[c + 1] as usize];
        let mut w = 0i64;
        for &t in tris {
            let corners = self.mesh.corners(t as usize);
            // The cell holds every triangle whose box holds `q`'s `x, y`.
            if on_triangle(corners, q) {
                return 0.5;
            }
            w += crossing(corners, q);
        }
        w as f64
    }
}

/// What the ray from `q` towards `+z` counts for triangle `t`: ±1 (the sign of its normal's
/// `z`) where it passes through the triangle (module docs: `q` moved by `(ε, ε²)`), else 0.
fn crossing(t: [Vec3; 3], q: Vec3) -> i64 {
    let xy = |p: Vec3| Coord { x: f64::from(p.x), y: f64::from(p.y) };
    let [a, b, c] = t.map(xy);
    let orientation = robust::orient2d(a, b, c);
    if orientation == 0.0 {
        return 0;
    }
    let s = orientation.signum();
    let p = xy(q);
    let inside = [(a, b), (b, c), (c, a)].iter().all(|&(u, v)| side(u, v, p) == s);
    if !inside {
        return 0;
    }
    // Positive where `q` lies below the plane for a triangle counterclockwise from above.
    let below = orient3d(t, q) * s > 0.0;
    if below { s as i64 } else { 0 }
}

/// Whether `q` lies on the closed triangle `t`: in its plane and, in a projection on a
/// coordinate plane where it has area (one exists unless it has none), inside it or on its
/// border. Exact.
fn on_triangle(t: [Vec3; 3], q: Vec3) -> bool {
    let (lo, hi) = (t[0].min(t[1]).min(t[2]), t[0].max(t[1]).max(t[2]));
    if !(q.cmpge(lo).all() && q.cmple(hi).all()) || orient3d(t, q) != 0.0 {
        return false;
    }
    for (i, j) in [(0, 1), (0, 2), (1, 2)] {
        let on = |p: Vec3| Coord { x: f64::from(p[i]), y: f64::from(p[j]) };
        let area = robust::orient2d(on(t[0]), on(t[1]), on(t[2]));
        if area != 0.0 {
            return [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])]
                .iter()
                .all(|&(u, v)| robust::orient2d(on(u), on(v), on(q)) * area >= 0.0);
        }
    }
    false
}

/// Shewchuk's exact `orient3d` of triangle `t` and point `q`.
fn orient3d(t: [Vec3; 3], q: Vec3) -> f64 {
    let c = |p: Vec3| Coord3D { x: f64::from(p.x), y: f64::from(p.y), z: f64::from(p.z) };
    robust::orient3d(c(t[0]), c(t[1]), c(t[2]), c(q))
}

/// The side (±1) of the directed line `u → v` (`u ≠ v`) that `p` moved by `(ε, ε²)` lies on:
/// the sign of `orient2d(u, v, p) + ε (u.y − v.y) + ε² (v.x − u.x)`.
fn side(u: Coord<f64>, v: Coord<f64>, p: Coord<f64>) -> f64 {
    let d = robust::orient2d(u, v, p);
    if d != 0.0 {
        d.signum()
    } else if u.y != v.y {
        (u.y - v.y).signum()
    } else {
        (v.x - u.x).signum()
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64;

    use super::*;
    use crate::geom::winding::WindingTree;

    /// Points whose rays run through the cube's face diagonals, edges and vertices: every tie
    /// the moved ray has to settle; 1/2 on the walls.
    #[test]
    fn a_cube_is_one_inside_and_zero_outside_even_through_its_edges() {
        let cube = crate::io::tests::cube();
        let rays = RayWinding::new(&cube);
        for &x in &[0.0, 0.25, 0.5, 1.0] {
            for &y in &[0.0, 0.5, 0.75, 1.0] {
                let wall = x == 0.0 || x == 1.0 || y == 0.0 || y == 1.0;
                for &z in &[-1.0, 0.5, 2.0] {
                    let q = Vec3::new(x, y, z);
                    let expected = match (z == 0.5, wall) {
                        (true, true) => 0.5,
                        (true, false) => 1.0,
                        (false, _) => 0.0,
                    };
                    assert_eq!(rays.winding_number(q), expected, "{q}");
                }
            }
        }
        for q in [Vec3::new(2.0, 0.5, 0.5), Vec3::new(0.5, -1.0, 0.5), Vec3::splat(f32::NAN)] {
            assert_eq!(rays.winding_number(q), 0.0, "{q}");
        }
        // On the surface: faces (the top one, horizontal, too), edges, a vertex.
        for q in
            [[0.0, 0.5, 0.5], [0.5, 0.5, 1.0], [0.5, 0.5, 0.0], [1.0, 1.0, 0.5], [0.0, 0.0, 0.0]]
        {
            assert_eq!(rays.winding_number(Vec3::from(q)), 0.5, "{q:?}");
        }
    }

    /// Two cubes that overlap: 2 in the overlap, as the generalized winding number.
    #[test]
    fn overlapping_parts_count_twice() {
        let a = crate::io::tests::cube();
        let shifted: Vec<Vec3> = a.positions.iter().map(|&p| p + Vec3::splat(0.5)).collect();
        let k = a.positions.len() as u32;
        let positions = a.positions.iter().copied().chain(shifted).collect();
        let triangles =
            a.triangles.iter().copied().chain(a.triangles.iter().map(|t| t.map(|i| i + k)));
        let mesh = TriMesh::new(positions, triangles.collect()).expect("mesh");
        let rays = RayWinding::new(&mesh);
        assert_eq!(rays.winding_number(Vec3::splat(0.75)), 2.0);
        assert_eq!(rays.winding_number(Vec3::splat(0.25)), 1.0);
        assert_eq!(rays.winding_number(Vec3::splat(1.25)), 1.0);
        assert_eq!(rays.winding_number(Vec3::new(1.25, 0.25, 0.25)), 0.0);
    }

    /// On a real closed mesh the counts are the winding tree's, rounded, at random points
    /// and at points on the mesh's own vertex coordinates (ties in `x, y`). The tree is read
    /// a little way along the move of the ray's point, which decides where the vertical line
    /// of a vertex meets the surface; on the surface itself (fandisk has a face at `x = 0`)
    /// the count is 1/2.
    #[test]
    fn counts_equal_the_winding_tree_on_a_closed_mesh() {
        let bytes = crate::io::tests::mesh_bytes("fandisk.obj");
        let raw = crate::io::read_mesh_bytes(&bytes, crate::io::MeshFormat::Obj).expect("fandisk");
        let (mesh, _) = raw.clean().expect("clean fandisk");
        let topo = mesh.topology();
        assert!(topo.is_watertight() && topo.misoriented_edges == 0);
        let (rays, tree) = (RayWinding::new(&mesh), WindingTree::build(&mesh));
        let (lo, hi) = mesh.bounds();
        let mut rng = Pcg64::seed_from_u64(7);
        let (mut inside, mut on_surface) = (0, 0);
        for n in 0..4000 {
            let q = if n % 2 == 0 {
                lo + (hi - lo) * Vec3::new(rng.random(), rng.random(), rng.random())
            } else {
                let v = mesh.positions[rng.random_range(0..mesh.positions.len())];
                Vec3::new(v.x, v.y, lo.z + (hi.z - lo.z) * rng.random::<f32>())
            };
            let w = tree.winding_number(q + 1e-5 * (hi - lo).length() * Vec3::new(1.0, 1e-3, 0.0));
            let r = rays.winding_number(q);
            if r == 0.5 {
                on_surface += 1;
            } else if (w - w.round()).abs() < 0.05 {
                // Within rounding of the surface the tree's value is not an integer.
                assert_eq!(r, w.round(), "{q}: tree {w}");
                inside += usize::from(w > 0.5);
            }
        }
        assert!(inside > 200 && on_surface < 400, "{inside} inside, {on_surface} on the surface");
    }

    /// Arbitrary closed meshes: icospheres with random radii per vertex, their vertices
    /// snapped to a lattice of 1/16 and queried on a lattice of 1/32, so that rays run through
    /// vertices and along edges all the time; each with a shifted copy, so that parts overlap
    /// (winding number 2). The counts equal the tree's read a little way along the move.
    #[test]
    fn counts_equal_the_winding_tree_on_random_lattice_meshes() {
        let snap = |x: f32| (x * 16.0).round() / 16.0;
        let (mut checked, mut twice) = (0, 0);
        for seed in 0..6 {
            let mut rng = crate::geom::closest::test_meshes::rng(seed);
            let sphere = crate::geom::closest::test_meshes::icosphere(2, 1.0);
            let positions: Vec<Vec3> = sphere
                .positions
                .iter()
                .map(|&p| (p * rng.random_range(0.6..1.0f32)).map(snap))
                .collect();
            let k = positions.len() as u32;
            let shifted = positions.iter().map(|&p| p + Vec3::new(0.5, 0.25, 0.0));
            let triangles = sphere.triangles.iter().copied();
            let mesh = TriMesh::new(
                positions.iter().copied().chain(shifted).collect(),
                triangles.clone().chain(triangles.map(|t| t.map(|i| i + k))).collect(),
            )
            .expect("mesh");
            let topo = mesh.topology();
            if !(topo.is_watertight() && topo.misoriented_edges == 0) {
                continue; // snapping folded a triangle onto another
            }
            let (rays, tree) = (RayWinding::new(&mesh), WindingTree::build(&mesh));
            for n in 0..3000 {
                let q = Vec3::new(
                    rng.random_range(-40..56) as f32,
                    rng.random_range(-40..48) as f32,
                    rng.random_range(-40..40) as f32,
                ) / 32.0;
                let w = tree.winding_number(q + Vec3::new(1e-5, 1e-8, 0.0));
                let r = rays.winding_number(q);
                if r != 0.5 && (w - w.round()).abs() < 0.05 {
                    assert_eq!(r, w.round(), "seed {seed}, point {n} {q}: tree {w}");
                    checked += 1;
                    twice += usize::from(r == 2.0);
                }
            }
        }
        assert!(checked > 6000 && twice > 100, "{checked} points checked, {twice} at 2");
    }
}
