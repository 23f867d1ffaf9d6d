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
//! igea (268,686 triangles, 367² cells, 5.8 entries a triangle) the build takes 8–18 ms on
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
    /// The cells, over the mesh's `x, y` bounds.
    columns: Columns,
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
            let columns = Columns::new(lo, hi, cells);
            let spans: Vec<[usize; 4]> = (0..n)
                .into_par_iter()
                .map(|t| {
                    let (lo, hi) = corner_box(mesh.corners(t));
                    columns.span(lo, hi)
                })
                .collect();
            let total: u64 =
                spans.iter().map(|s| ((s[1] - s[0] + 1) * (s[3] - s[2] + 1)) as u64).sum();
            if cells > 1 && total > ENTRY_BUDGET * n as u64 + (cells * cells) as u64 {
                cells /= 2;
                continue;
            }
            let (start, list) = columns.buckets(spans.iter().copied().enumerate());
            return RayWinding { mesh, columns, start, list };
        }
    }
}

/// A uniform grid over a rectangle of the `x, y` plane: the bases of the columns along `z`
/// that the rays run up.
#[derive(Debug, Clone, Copy)]
struct Columns {
    /// The rectangle, and cells per unit length, per axis.
    lo: [f64; 2],
    hi: [f64; 2],
    scale: [f64; 2],
    /// Cells per axis.
    cells: usize,
}

impl Columns {
    fn new(lo: [f64; 2], hi: [f64; 2], cells: usize) -> Columns {
        let scale = std::array::from_fn(|a| {
            let extent = hi[a] - lo[a];
            if extent > 0.0 { cells as f64 / extent } else { 0.0 }
        });
        Columns { lo, hi, scale, cells }
    }

    /// The cell of coordinate `x` along axis `a`, clamped into the grid: monotone in `x`, so
    /// a point in a box lies in a cell of the box's span.
    fn cell(&self, x: f64, a: usize) -> usize {
        floor_index((x - self.lo[a]) * self.scale[a], self.cells as u32 - 1) as usize
    }

    /// The cells `[x0, x1] × [y0, y1]` that the box `lo..=hi` overlaps.
    fn span(&self, lo: Vec3, hi: Vec3) -> [usize; 4] {
        [
            self.cell(f64::from(lo.x), 0),
            self.cell(f64::from(hi.x), 0),
            self.cell(f64::from(lo.y), 1),
            self.cell(f64::from(hi.y), 1),
        ]
    }

    /// The cell of `q`'s column; `None` outside the rectangle, and for NaN.
    fn column_of(&self, q: Vec3) -> Option<usize> {
        let (x, y) = (f64::from(q.x), f64::from(q.y));
        (x >= self.lo[0] && x <= self.hi[0] && y >= self.lo[1] && y <= self.hi[1])
            .then(|| self.cell(x, 0) * self.cells + self.cell(y, 1))
    }

    /// The items of every cell, in the order of `items` (a counting sort), from each item's
    /// span: `list[start[c]..start[c + 1]]` for cell `c = i · cells + j`.
    fn buckets(
        &self,
        items: impl Iterator<Item = (usize, [usize; 4])> + Clone,
    ) -> (Vec<u32>, Vec<u32>) {
        let cells = self.cells;
        let mut start = vec![0u32; cells * cells + 1];
        for (_, s) in items.clone() {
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
        for (item, s) in items {
            for i in s[0]..=s[1] {
                for j in s[2]..=s[3] {
                    let at = &mut next[i * cells + j];
                    list[*at as usize] = item as u32;
                    *at += 1;
                }
            }
        }
        (start, list)
    }
}

/// The box of a triangle's corners.
fn corner_box(p: [Vec3; 3]) -> (Vec3, Vec3) {
    (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]))
}

impl WindingNumber for RayWinding<'_> {
    /// An integer, 0 outside the mesh's `x, y` bounds; 1/2 on the surface.
    fn winding_number(&self, q: Vec3) -> f64 {
        // On the upper bound the moved point is past every triangle.
        let Some(c) = self.columns.column_of(q) else {
            return 0.0;
        };
        let tris = &self.list[self.start[c] as usize..self.start[c + 1] as usize];
        let mut w = 0i64;
        for &t in tris {
            // The cell holds every triangle whose box holds `q`'s `x, y`.
            match count(self.mesh.corners(t as usize), q) {
                Some(c) => w += c,
                None => return 0.5,
            }
        }
        w as f64
    }
}

/// The winding numbers of `mesh` (closed and consistently oriented, as for
/// [`RayWinding::new`]) at `points`, the same as [`RayWinding`]'s, without its triangle
/// lists: the points are bucketed into cells instead (about one a cell), each triangle reads
/// the cells its box overlaps and counts at the points the box holds. The counts are
/// integers (or mark a point on the surface), so their order changes nothing. Cost: a pass
/// over the triangles' boxes and a test per point in the cells read, `O(T · P)` at worst
/// (boxes across every cell). For the few voxels whose signs are in doubt it is a fraction of
/// the lists' build: 224 points of igea take 2.6–5 ms on the 2-core machine, the build 8–12 ms
/// the same day.
pub fn winding_numbers_at(mesh: &TriMesh, points: &[Vec3]) -> Vec<f64> {
    // A point that is not finite lies in no box, as it lies outside the cells' bounds.
    let finite: Vec<u32> =
        (0..points.len() as u32).filter(|&i| points[i as usize].truncate().is_finite()).collect();
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for &i in &finite {
        let q = points[i as usize];
        for (a, x) in [q.x, q.y].into_iter().enumerate() {
            lo[a] = lo[a].min(f64::from(x));
            hi[a] = hi[a].max(f64::from(x));
        }
    }
    if finite.is_empty() {
        return vec![0.0; points.len()];
    }
    // About one point a cell where they spread evenly.
    let cells = ((finite.len() as f64).sqrt().ceil() as usize).clamp(1, 1024);
    let columns = Columns::new(lo, hi, cells);
    let (start, list) = columns.buckets(finite.iter().map(|&i| {
        let q = points[i as usize];
        let (c0, c1) = (columns.cell(f64::from(q.x), 0), columns.cell(f64::from(q.y), 1));
        (i as usize, [c0, c0, c1, c1])
    }));
    // Each triangle's counts at the points its box holds, gathered per job: their order
    // changes no sum.
    let counts: Vec<Vec<(u32, Option<i64>)>> = (0..mesh.triangles.len())
        .into_par_iter()
        .fold(Vec::new, |mut counts, t| {
            let corners = mesh.corners(t);
            let (blo, bhi) = corner_box(corners);
            // A box clear of the points' rectangle holds none of them.
            if f64::from(bhi.x) < lo[0]
                || f64::from(blo.x) > hi[0]
                || f64::from(bhi.y) < lo[1]
                || f64::from(blo.y) > hi[1]
            {
                return counts;
            }
            let [i0, i1, j0, j1] = columns.span(blo, bhi);
            for i in i0..=i1 {
                for j in j0..=j1 {
                    let c = i * columns.cells + j;
                    for &p in &list[start[c] as usize..start[c + 1] as usize] {
                        let q = points[p as usize];
                        if q.x >= blo.x && q.x <= bhi.x && q.y >= blo.y && q.y <= bhi.y {
                            counts.push((p, count(corners, q)));
                        }
                    }
                }
            }
            counts
        })
        .collect();
    let mut sums = vec![Some(0i64); points.len()];
    for (i, c) in counts.into_iter().flatten() {
        let sum = &mut sums[i as usize];
        *sum = sum.zip(c).map(|(a, b)| a + b);
    }
    sums.into_iter().map(|s| s.map_or(0.5, |w| w as f64)).collect()
}

/// What triangle `t` adds to the winding number at `q`: its [`crossing`], or `None` where `q`
/// lies on it.
fn count(t: [Vec3; 3], q: Vec3) -> Option<i64> {
    (!on_triangle(t, q)).then(|| crossing(t, q))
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

    /// [`winding_numbers_at`] against `rays` at all of `qs`, at a few of them (most cells
    /// empty), and with points that are not finite among them.
    fn same_at_points(mesh: &TriMesh, rays: &RayWinding<'_>, qs: &[Vec3]) {
        let few: Vec<Vec3> = qs.iter().step_by(qs.len() / 7 + 1).copied().collect();
        let odd = [Vec3::NAN, Vec3::new(f32::INFINITY, 0.0, 0.0), Vec3::new(0.0, f32::NAN, 1.0)];
        let mixed: Vec<Vec3> = few.iter().chain(&odd).copied().collect();
        for points in [qs, &few, &mixed] {
            let expected: Vec<f64> = points.iter().map(|&q| rays.winding_number(q)).collect();
            assert_eq!(winding_numbers_at(mesh, points), expected);
        }
        assert!(winding_numbers_at(mesh, &[]).is_empty());
    }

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
        let lattice: Vec<Vec3> = (0..5 * 5 * 4)
            .map(|n| Vec3::new((n % 5) as f32, (n / 5 % 5) as f32, (n / 25) as f32 - 1.0) / 4.0)
            .collect();
        same_at_points(&cube, &rays, &lattice);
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
        let mut qs = Vec::new();
        for n in 0..4000 {
            let q = if n % 2 == 0 {
                lo + (hi - lo) * Vec3::new(rng.random(), rng.random(), rng.random())
            } else {
                let v = mesh.positions[rng.random_range(0..mesh.positions.len())];
                Vec3::new(v.x, v.y, lo.z + (hi.z - lo.z) * rng.random::<f32>())
            };
            qs.push(q);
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
        same_at_points(&mesh, &rays, &qs);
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
            let mut qs = Vec::new();
            for n in 0..3000 {
                let q = Vec3::new(
                    rng.random_range(-40..56) as f32,
                    rng.random_range(-40..48) as f32,
                    rng.random_range(-40..40) as f32,
                ) / 32.0;
                qs.push(q);
                let w = tree.winding_number(q + Vec3::new(1e-5, 1e-8, 0.0));
                let r = rays.winding_number(q);
                if r != 0.5 && (w - w.round()).abs() < 0.05 {
                    assert_eq!(r, w.round(), "seed {seed}, point {n} {q}: tree {w}");
                    checked += 1;
                    twice += usize::from(r == 2.0);
                }
            }
            same_at_points(&mesh, &rays, &qs);
        }
        assert!(checked > 6000 && twice > 100, "{checked} points checked, {twice} at 2");
    }
}
