//! Generalized winding numbers (Jacobson et al. 2013) with the fast hierarchical evaluation of
//! Barill et al. 2018 ("Fast winding numbers for soups and clouds").
//!
//! `w(q) = Σ Ω_t(q) / 4π` over the triangles' signed solid angles (van Oosterom & Strackee
//! 1983). For a closed, outward-oriented mesh `w` is 1 inside and 0 outside; it stays meaningful
//! where the pseudonormal sign is not: self-intersections (`w = 2` in an overlap), folds, holes.
//! Inside is `w ≥ 1/2`.
//!
//! Far from a cluster of triangles its contribution is a dipole: with area-weighted normal sum
//! `N` and area centroid `p̃`, `w ≈ N·(p̃ - q) / (4π |p̃ - q|³)`, used when `|q - p̃| > β r`
//! (`r` the cluster's radius around `p̃`, `β = 2`). Clusters are the nodes of an obvhs BVH.
//! Near the surface the query opens nodes down to exact per-triangle solid angles.
//!
//! Cost: build `O(T log T)`; a query `O(log T)` far from the surface and a few hundred
//! triangle terms near it. Sums in `f64`; deterministic (fixed traversal order).

use std::f64::consts::PI;
use std::time::Duration;

use glam::{DVec3, Vec3, Vec3A};
use obvhs::BvhBuildParams;
use obvhs::aabb::Aabb;
use obvhs::bvh2::builder::build_bvh2;
use obvhs::triangle::Triangle;

use crate::geom::mesh::TriMesh;

/// Dipole acceptance ratio: a node is approximated when `|q - p̃| > BETA · r`. Barill et al.
/// report about 1e-3 absolute error at 2, far below the 1/2 threshold the sign uses.
const BETA: f64 = 2.0;

/// A mesh prepared for fast winding-number queries.
pub struct WindingTree {
    /// The triangles' corners in the tree's order: leaf `node` holds
    /// `corners[node.first..node.first + node.count]`. Kept in `f32`, as in the mesh, and
    /// widened per use: the same values at half the memory of `f64`.
    corners: Vec<[Vec3; 3]>,
    nodes: Vec<Node>,
}

#[derive(Clone, Copy)]
struct Node {
    /// Area-weighted normal sum (`Σ a_t n_t`, i.e. half the cross products).
    normal_sum: DVec3,
    /// Area centroid.
    center: DVec3,
    /// Largest distance from `center` to a corner of the node's triangles.
    radius: f64,
    /// Children `first, first + 1` when `count == 0`; else triangles `first..first + count` of
    /// the tree's order.
    first: u32,
    count: u32,
}

impl WindingTree {
    /// Builds the tree for `mesh` (any frame; queries in the same frame).
    ///
    /// The BVH's build input is freed before the dipole data is made: the build is the encode's
    /// peak of memory when signs need repair.
    pub fn build(mesh: &TriMesh) -> WindingTree {
        // The builder reads the triangles' boxes only (without pre-splits), so it is given
        // the boxes: the same tree as from the triangles, with two thirds of the input.
        let bvh = {
            let boxes: Vec<Aabb> = (0..mesh.triangles.len())
                .map(|t| {
                    let v = mesh.corners(t).map(Vec3A::from);
                    Triangle { v0: v[0], v1: v[1], v2: v[2] }.aabb()
                })
                .collect();
            let mut params = BvhBuildParams::fast_build();
            params.max_prims_per_leaf = 8;
            params.pre_split = false;
            build_bvh2(&boxes, params, &mut Duration::default())
        };
        let corners: Vec<[Vec3; 3]> =
            bvh.primitive_indices.iter().map(|&t| mesh.corners(t as usize)).collect();
        let mut nodes: Vec<Node> = bvh
            .nodes
            .iter()
            .map(|n| Node {
                normal_sum: DVec3::ZERO,
                center: DVec3::ZERO,
                radius: 0.0,
                first: n.first_index,
                count: n.prim_count,
            })
            .collect();
        let boxes: Vec<(DVec3, DVec3)> = bvh
            .nodes
            .iter()
            .map(|n| (Vec3::from(n.aabb.min).as_dvec3(), Vec3::from(n.aabb.max).as_dvec3()))
            .collect();
        drop(bvh);
        if !nodes.is_empty() {
            fill(&mut nodes, &corners, &boxes, 0);
        }
        WindingTree { corners, nodes }
    }
}

/// Winding numbers at points of a mesh's frame: [`WindingTree`] for any mesh,
/// [`crate::geom::ray_winding::RayWinding`], exact and cheaper to build, for closed and
/// consistently oriented ones.
pub trait WindingNumber: Send + Sync {
    /// The winding number at `q`.
    fn winding_number(&self, q: Vec3) -> f64;

    /// Whether `q` is inside (`w ≥ 1/2`).
    fn is_inside(&self, q: Vec3) -> bool {
        self.winding_number(q) >= 0.5
    }
}

impl WindingNumber for WindingTree {
    fn winding_number(&self, q: Vec3) -> f64 {
        if self.nodes.is_empty() {
            return 0.0;
        }
        let q = q.as_dvec3();
        let mut sum = 0.0;
        let mut stack = vec![0u32];
        while let Some(i) = stack.pop() {
            let node = &self.nodes[i as usize];
            let d = node.center - q;
            let dist = d.length();
            if node.count == 0 && dist > BETA * node.radius {
                sum += node.normal_sum.dot(d) / (dist * dist * dist);
                continue;
            }
            if node.count == 0 {
                stack.push(node.first + 1);
                stack.push(node.first);
                continue;
            }
            for t in &self.corners[node.first as usize..(node.first + node.count) as usize] {
                sum += 2.0 * solid_angle(t.map(Vec3::as_dvec3), q);
            }
        }
        sum / (4.0 * PI)
    }
}

/// Half the signed solid angle of triangle `t` seen from `q` (van Oosterom & Strackee):
/// `atan2(a·(b×c), |a||b||c| + (a·b)|c| + (b·c)|a| + (c·a)|b|)`.
fn solid_angle(t: [DVec3; 3], q: DVec3) -> f64 {
    let [a, b, c] = t.map(|p| p - q);
    let (la, lb, lc) = (a.length(), b.length(), c.length());
    let num = a.dot(b.cross(c));
    let den = la * lb * lc + a.dot(b) * lc + b.dot(c) * la + c.dot(a) * lb;
    num.atan2(den)
}

/// Fills the dipole data of node `i` and its subtree (post-order) and returns its normal sum,
/// area-weighted centroid sum and area. The radius is bounded by the node's box, which holds
/// every corner of its triangles.
fn fill(
    nodes: &mut [Node],
    corners: &[[Vec3; 3]],
    boxes: &[(DVec3, DVec3)],
    i: usize,
) -> (DVec3, DVec3, f64) {
    let node = nodes[i];
    let (normal_sum, weighted, area) = if node.count == 0 {
        let l = fill(nodes, corners, boxes, node.first as usize);
        let r = fill(nodes, corners, boxes, node.first as usize + 1);
        (l.0 + r.0, l.1 + r.1, l.2 + r.2)
    } else {
        let mut acc = (DVec3::ZERO, DVec3::ZERO, 0.0);
        for t in &corners[node.first as usize..(node.first + node.count) as usize] {
            let [p0, p1, p2] = t.map(Vec3::as_dvec3);
            let cross = (p1 - p0).cross(p2 - p0);
            let area = 0.5 * cross.length();
            acc.0 += 0.5 * cross;
            acc.1 += area * (p0 + p1 + p2) / 3.0;
            acc.2 += area;
        }
        acc
    };
    let (lo, hi) = boxes[i];
    let center = if area > 0.0 { weighted / area } else { 0.5 * (lo + hi) };
    let far = DVec3::new(
        (center.x - lo.x).abs().max((hi.x - center.x).abs()),
        (center.y - lo.y).abs().max((hi.y - center.y).abs()),
        (center.z - lo.z).abs().max((hi.z - center.z).abs()),
    );
    nodes[i].normal_sum = normal_sum;
    nodes[i].center = center;
    nodes[i].radius = far.length();
    (normal_sum, weighted, area)
}
