//! Overlapping bodies (SPEC §2): a closed mesh made of several closed parts that overlap, or
//! that sit one inside another, means their union, but each part's surface inside another
//! part would give tokens whose planes the decoder reconstructs as inner walls: the pseudonormal
//! (and the winding number at the voxel centre) only says on which side of that wall a centre
//! lies, not that both sides are inside.
//!
//! A token is *internal* when its closest point lies inside another part, so that both sides
//! of the surface there are inside the union, and its whole voxel is inside the union. Those
//! tokens are dropped; the voxels they leave join the inside regions of the decoder's labels,
//! so the decode is the union's surface.
//!
//! It runs on closed meshes signed by pseudonormals only: a mesh signed by winding numbers is
//! open, its parts' winding numbers are not 0 or 1, and the test would drop open sheets.
//!
//! Only parts whose bounding boxes overlap can hold internal surface, so the test runs only on
//! tokens whose closest point lies in the overlap of its part's box with another's: a mesh of
//! one part, or of parts apart, is untouched (same tokens as without this step). Parts are
//! the vertex-connected components.
//!
//! A single part that crosses through itself (a tube through its own body) has inner walls
//! too, which no box test finds: surface with the inside on both sides, bounded by the curves
//! where the mesh crosses itself. On one side of such a wall the pseudonormal calls inside
//! centres outside, and the sign repair flips them by the winding number; [`InnerWalls`]
//! floods the walls from the triangles of those voxels' closest points, and the tokens on
//! them are tested like those of overlapping parts (`inside_on_both_sides`, then
//! `corners_inside`). A mesh whose signs all stood is untouched. A wall that no flipped sign
//! borders stays: a singular self-contact (a spindle torus, whose sheets all meet at two
//! points) calls no pair of planes into question.
//!
//! Cost: components and boxes `O(T + V)`, a sweep over the parts' boxes, a winding-number tree
//! per part that overlaps another (`O(T log T)` in all); then per token on such a part, the
//! winding numbers of the parts whose boxes hold its closest point (mostly far from their
//! surfaces: `O(log T)` each), and for the tokens inside them, 8 of the whole mesh. Where signs
//! flipped: the edges (`O(T log T)`), 2 winding numbers per triangle the flood reaches, and 2
//! per token on those triangles, 8 more for those on a wall.

use glam::Vec3;
use rayon::prelude::*;

use crate::decode::cube::CORNER_OFFSETS;
use crate::encode::sign::Pseudonormals;
use crate::geom::mesh::{TriMesh, UnionFind};
use crate::geom::winding::{WindingNumber, WindingTree};

/// The parts of a mesh whose boxes overlap, each with its own winding-number tree.
pub struct Overlaps {
    /// Per triangle, its part.
    part: Vec<u32>,
    /// Per part, its box, grown by the margin of [`Overlaps::find`].
    bounds: Vec<(Vec3, Vec3)>,
    /// Per part, the parts whose boxes overlap its box.
    neighbours: Vec<Vec<u32>>,
    /// Per part with neighbours, the tree of its triangles alone.
    trees: Vec<Option<WindingTree>>,
}

impl Overlaps {
    /// The overlaps of the parts of `mesh`, each box grown by `margin` on every side; `None`
    /// when no two parts' boxes overlap.
    pub fn find(mesh: &TriMesh, margin: f32) -> Option<Overlaps> {
        let mut uf = UnionFind::new(mesh.positions.len());
        for t in &mesh.triangles {
            uf.union(t[0], t[1]);
            uf.union(t[0], t[2]);
        }
        // Parts numbered by their first triangle, so that the numbering is the mesh's order.
        let mut number = vec![u32::MAX; mesh.positions.len()];
        let mut bounds: Vec<(Vec3, Vec3)> = Vec::new();
        let part: Vec<u32> = mesh
            .triangles
            .iter()
            .map(|t| {
                let root = uf.find(t[0]) as usize;
                if number[root] == u32::MAX {
                    number[root] = bounds.len() as u32;
                    bounds.push((Vec3::INFINITY, Vec3::NEG_INFINITY));
                }
                let p = number[root];
                let b = &mut bounds[p as usize];
                for &i in t {
                    b.0 = b.0.min(mesh.positions[i as usize]);
                    b.1 = b.1.max(mesh.positions[i as usize]);
                }
                p
            })
            .collect();
        for b in &mut bounds {
            *b = (b.0 - margin, b.1 + margin);
        }
        // Sweep along x: each box meets the boxes that start before it ends.
        let mut order: Vec<u32> = (0..bounds.len() as u32).collect();
        order.sort_by(|&a, &b| bounds[a as usize].0.x.total_cmp(&bounds[b as usize].0.x));
        let mut neighbours = vec![Vec::new(); bounds.len()];
        for (n, &a) in order.iter().enumerate() {
            let (alo, ahi) = bounds[a as usize];
            for &b in &order[n + 1..] {
                let (blo, bhi) = bounds[b as usize];
                if blo.x > ahi.x {
                    break;
                }
                if alo.max(blo).cmple(ahi.min(bhi)).all() {
                    neighbours[a as usize].push(b);
                    neighbours[b as usize].push(a);
                }
            }
        }
        if neighbours.iter().all(Vec::is_empty) {
            return None;
        }
        let mut triangles = vec![Vec::new(); bounds.len()];
        for (t, &p) in mesh.triangles.iter().zip(&part) {
            if !neighbours[p as usize].is_empty() {
                triangles[p as usize].push(*t);
            }
        }
        let trees = triangles
            .into_par_iter()
            .map(|mut tris| {
                (!tris.is_empty()).then(|| {
                    // The part's own vertices only: a copy of them all per part would be
                    // quadratic in a mesh of many parts.
                    let mut used: Vec<u32> = tris.iter().flatten().copied().collect();
                    used.sort_unstable();
                    used.dedup();
                    for t in &mut tris {
                        *t = t.map(|i| used.binary_search(&i).unwrap_or_default() as u32);
                    }
                    let positions = used.iter().map(|&i| mesh.positions[i as usize]).collect();
                    WindingTree::build(&TriMesh { positions, triangles: tris })
                })
            })
            .collect();
        Some(Overlaps { part, bounds, neighbours, trees })
    }

    /// The winding number at `q` of the parts `parts` whose boxes hold `q` (0 for the others:
    /// a closed part's winding number is 0 outside it).
    fn winding_of(&self, parts: impl Iterator<Item = u32>, q: Vec3) -> f64 {
        parts
            .filter(|&b| {
                let (lo, hi) = self.bounds[b as usize];
                q.cmpge(lo).all() && q.cmple(hi).all()
            })
            .filter_map(|b| self.trees[b as usize].as_ref())
            .map(|tree| tree.winding_number(q))
            .sum()
    }

    /// Whether the token of the voxel `[lo, lo + h]³`, whose closest point `point` lies on
    /// triangle `triangle`, is internal (module docs): `point` is clearly inside the other
    /// parts, and so is every corner of the voxel for the whole mesh (`tree`).
    ///
    /// Inside the other parts, both sides of the surface at `point` are inside the union: the
    /// part of `point` only adds its own 0 or 1. The corners make dropping safe: a voxel that no
    /// surface crosses has one winding number, so an uncovered cell that shares a face with a
    /// dropped voxel is inside like its corners. The cells a dropped token leaves thus join an
    /// inside region of the decoder's labels, never the outside: dropping cannot open the
    /// union's surface.
    pub fn is_internal(
        &self,
        tree: &dyn WindingNumber,
        triangle: u32,
        point: Vec3,
        lo: Vec3,
        h: f32,
    ) -> bool {
        let a = self.part[triangle as usize] as usize;
        let others = self.neighbours[a].iter().copied();
        self.winding_of(others, point) >= 0.5 + CLEAR_MARGIN && corners_inside(tree, lo, h)
    }
}

/// Whether the whole mesh (`tree`) is clearly inside at `point ± step`, a short step off the
/// surface along its normal on either side: `point` is on an inner wall of a part that crosses
/// through itself. Dropping a token there is safe where [`corners_inside`] also holds (the
/// argument of [`Overlaps::is_internal`]). A zero step (no normal) is never inside.
///
/// The step must be far enough from the surface for its own triangles to count fully, and
/// near enough that another sheet rarely lies in between; where one does, a side reads
/// outside and the surface counts as outer.
fn inside_on_both_sides(tree: &dyn WindingNumber, point: Vec3, step: Vec3) -> bool {
    step != Vec3::ZERO
        && [point + step, point - step]
            .iter()
            .all(|&q| tree.winding_number(q) >= 0.5 + CLEAR_MARGIN)
}

/// Whether every corner of the voxel `[lo, lo + h]³` is clearly inside the mesh of `tree`.
fn corners_inside(tree: &dyn WindingNumber, lo: Vec3, h: f32) -> bool {
    CORNER_OFFSETS
        .iter()
        .all(|o| tree.winding_number(lo + h * Vec3::from(o.map(f32::from))) >= 0.5 + CLEAR_MARGIN)
}

/// The triangles where a mesh that crosses itself may have inner walls: the seed triangles
/// (the closest triangles of voxels whose signs flipped, near a wall or on one, which a
/// crossing curve may cut into pieces of either kind), and the triangles reached from them
/// across edges through triangles that have the mesh's inside on both sides.
pub struct InnerWalls {
    /// Per triangle, whether tokens on it are to be tested.
    marked: Vec<bool>,
}

/// How far off a triangle's centroid, along its normal, [`InnerWalls::find`] reads the
/// winding number, in normalized units (the mesh spans about 1): clear of the triangle's own
/// rounding, closer than other sheets but near where the mesh crosses.
const WALL_STEP: f32 = 1e-4;

impl InnerWalls {
    /// The inner-wall triangles of `mesh`, flooded from `seeds` (ascending), with the whole
    /// mesh's winding numbers `tree` and face normals from `normals`.
    pub fn find(
        mesh: &TriMesh,
        tree: &dyn WindingNumber,
        normals: &Pseudonormals,
        seeds: &[u32],
    ) -> InnerWalls {
        let mut pairs: Vec<(u32, u32)> = Vec::new();
        mesh.for_each_edge(|edge| {
            for a in edge {
                for b in edge {
                    if a.triangle != b.triangle {
                        pairs.push((a.triangle, b.triangle));
                    }
                }
            }
        });
        pairs.sort_unstable();
        pairs.dedup();
        let neighbours = |t: u32| {
            let first = pairs.partition_point(|p| p.0 < t);
            pairs[first..].iter().take_while(move |p| p.0 == t).map(|p| p.1)
        };
        let mut marked = vec![false; mesh.triangles.len()];
        for &t in seeds {
            marked[t as usize] = true;
        }
        let mut frontier: Vec<u32> = seeds.iter().flat_map(|&t| neighbours(t)).collect();
        let mut seen = marked.clone();
        while !frontier.is_empty() {
            frontier.sort_unstable();
            frontier.dedup();
            frontier.retain(|&t| !std::mem::replace(&mut seen[t as usize], true));
            let walls: Vec<u32> = frontier
                .par_iter()
                .copied()
                .filter(|&t| {
                    let [a, b, c] = mesh.corners(t as usize);
                    let step = WALL_STEP * normals.face_normal(t);
                    inside_on_both_sides(tree, (a + b + c) / 3.0, step)
                })
                .collect();
            frontier.clear();
            for t in walls {
                marked[t as usize] = true;
                frontier.extend(neighbours(t));
            }
        }
        InnerWalls { marked }
    }

    /// Whether the token of the voxel `[lo, lo + h]³`, whose closest point `point` lies on
    /// triangle `triangle` where the pseudonormal is `normal`, is on an inner wall:
    /// `triangle` is marked, the mesh is inside on both sides of `point`, and the voxel is
    /// inside at every corner.
    pub fn holds(
        &self,
        tree: &dyn WindingNumber,
        triangle: u32,
        point: Vec3,
        normal: Vec3,
        lo: Vec3,
        h: f32,
    ) -> bool {
        // A tenth of a voxel: see [`inside_on_both_sides`].
        self.marked[triangle as usize]
            && inside_on_both_sides(tree, point, 0.1 * h * normal)
            && corners_inside(tree, lo, h)
    }
}

/// A winding number counts as inside only this far above `1/2`: a point on another part's
/// surface (parts that touch, CAD faces on grid planes) is not clearly inside it.
pub const CLEAR_MARGIN: f64 = 0.25;

#[cfg(test)]
mod tests {
    use super::*;

    /// An outward axis-aligned box `[lo, hi]` as 12 triangles, its vertices after `first`.
    fn push_box(mesh: &mut TriMesh, lo: Vec3, hi: Vec3) {
        let first = mesh.positions.len() as u32;
        for i in 0..8 {
            let pick = |bit: u32, a: f32, b: f32| if i & bit == 0 { a } else { b };
            mesh.positions.push(Vec3::new(
                pick(1, lo.x, hi.x),
                pick(2, lo.y, hi.y),
                pick(4, lo.z, hi.z),
            ));
        }
        let quads =
            [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        for q in quads {
            let q = q.map(|i| i + first);
            mesh.triangles.push([q[0], q[1], q[2]]);
            mesh.triangles.push([q[0], q[2], q[3]]);
        }
    }

    #[test]
    fn parts_apart_have_no_overlaps_and_overlapping_parts_find_their_shared_box() {
        let mut mesh = TriMesh { positions: Vec::new(), triangles: Vec::new() };
        push_box(&mut mesh, Vec3::ZERO, Vec3::ONE);
        push_box(&mut mesh, Vec3::splat(2.0), Vec3::splat(3.0));
        assert!(Overlaps::find(&mesh, 0.01).is_none());
        push_box(&mut mesh, Vec3::splat(0.5), Vec3::splat(1.5));
        let overlaps = Overlaps::find(&mesh, 0.0).expect("the third box overlaps the first");
        let tree = WindingTree::build(&mesh);
        // The first box's face x = 1 (its triangles 2 and 3 in `push_box`'s order).
        let t = (0..12u32).find(|&t| mesh.corners(t as usize).iter().all(|p| p.x == 1.0));
        let t = t.expect("a triangle on x = 1");
        let h = 0.1;
        // A voxel around the wall inside the third box is internal; one on the first box's
        // outer face is not.
        let internal = Vec3::new(1.0, 0.75, 0.75);
        assert!(overlaps.is_internal(&tree, t, internal, internal - 0.05, h));
        let outer = Vec3::new(1.0, 0.25, 0.25);
        assert!(!overlaps.is_internal(&tree, t, outer, outer - 0.05, h));
        // A voxel on the wall where it meets the third box's face y = 0.5: the wall is inside
        // the third box, but some corners are outside the union.
        let seam = Vec3::new(1.0, 0.52, 0.75);
        assert!(!overlaps.is_internal(&tree, t, seam, seam - 0.05, h));
    }
}
