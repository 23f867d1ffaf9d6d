//! Active voxels: the voxels whose closed cube a triangle of the mesh intersects (SPEC §2), each
//! with the list of triangles that intersect it, and the exact closest surface point of every
//! active voxel's centre found from those lists alone.
//!
//! Input: a mesh in the normalized frame and a [`Grid`]. The overlap test is the exact
//! separating-axis test of Akenine-Möller ("Fast 3D triangle-box overlap testing", 2001) in
//! `f64` grid units, closed (touching counts), so a face lying on a grid plane activates the
//! voxels on both sides.
//!
//! Triangle-driven: each triangle visits only the voxels of its own bounding box, so the cost is
//! `O(T + P log P)` for `P` (voxel, triangle) pairs, with no tree descent. The pairs are sorted
//! by `(voxel key, triangle)`, which makes the result independent of the thread count.

use glam::{DVec3, UVec3, Vec3};
use rayon::prelude::*;

use crate::geom::closest::{Feature, Hit, PreparedTriangles};
use crate::geom::grid::{CellIndex, Grid, pack, unpack};
use crate::geom::mesh::TriMesh;

/// Triangles per rayon task: big enough to amortize the per-task vectors.
const TRIANGLES_PER_TASK: usize = 4096;

/// The active voxels of a mesh with, per voxel, the triangles that intersect it (CSR layout).
#[derive(Debug, Clone)]
pub struct ActiveVoxels {
    /// The grid the voxels belong to.
    pub grid: Grid,
    /// Packed keys ([`crate::geom::grid::pack`]) of the active voxels, sorted ascending.
    pub keys: Vec<u64>,
    /// `tris[offsets[v]..offsets[v + 1]]` are the triangles intersecting voxel `v`, ascending.
    pub offsets: Vec<u32>,
    /// Triangle indices, grouped by voxel.
    pub tris: Vec<u32>,
    index: CellIndex,
}

impl ActiveVoxels {
    /// Finds the active voxels of `mesh` (normalized frame) on `grid`.
    pub fn find(mesh: &TriMesh, grid: Grid) -> ActiveVoxels {
        Self::find_where(mesh, grid, |_| true)
    }

    /// Finds the active voxels of `mesh` (normalized frame) on `grid` among the voxels that
    /// `keep` accepts; the others are skipped before their overlap test.
    pub fn find_where(
        mesh: &TriMesh,
        grid: Grid,
        keep: impl Fn(UVec3) -> bool + Sync,
    ) -> ActiveVoxels {
        let r = f64::from(grid.res());
        let to_grid = |p: Vec3| (p.as_dvec3() + 0.5) * r;
        let mut pairs: Vec<(u64, u32)> = (0..mesh.triangles.len())
            .into_par_iter()
            .chunks(TRIANGLES_PER_TASK)
            .map(|chunk| {
                let mut out = Vec::with_capacity(chunk.len() * 4);
                for t in chunk {
                    let tri = mesh.corners(t).map(to_grid);
                    overlapping_voxels(tri, grid.res(), &keep, |idx| {
                        out.push((pack(idx), t as u32));
                    });
                }
                out
            })
            .flatten()
            .collect();
        pairs.par_sort_unstable();

        let mut keys = Vec::new();
        let mut offsets = vec![0u32];
        let mut tris = Vec::with_capacity(pairs.len());
        for group in pairs.chunk_by(|a, b| a.0 == b.0) {
            keys.push(group[0].0);
            tris.extend(group.iter().map(|p| p.1));
            offsets.push(tris.len() as u32);
        }
        let index = CellIndex::new(grid.res(), &keys);
        ActiveVoxels { grid, keys, offsets, tris, index }
    }

    /// Number of active voxels.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether no voxel is active.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The triangles intersecting active voxel `v`.
    pub fn triangles_of(&self, v: usize) -> &[u32] {
        &self.tris[self.offsets[v] as usize..self.offsets[v + 1] as usize]
    }

    /// The position of the voxel `idx` in `keys`, if it is active.
    pub fn find_cell(&self, idx: UVec3) -> Option<usize> {
        self.index.find(&self.keys, idx)
    }

    /// The exact closest point of the mesh (its triangles `tris`) to the centre of active voxel `v`.
    ///
    /// Exact without a global search: voxel `v` is intersected by one of its own triangles, so
    /// the closest distance `d` is at most the half diagonal `h√3/2`, and every triangle closer
    /// than `d` meets the ball of radius `d` around the centre, which lies inside the 3×3×3
    /// voxels around `v`; such a triangle intersects one of those voxels, which is then active
    /// and lists it. Neighbours farther than the best distance so far are skipped, so a voxel
    /// whose surface passes within `h/2` of its centre reads only its own list. Ties go to the
    /// smallest triangle index, like [`crate::geom::closest::MeshBvh::closest`].
    pub fn closest_hit(&self, tris: &PreparedTriangles, v: usize) -> Hit {
        let idx = unpack(self.keys[v]);
        let h = self.grid.h();
        let c = self.grid.cell_center(idx).as_vec3();
        let mut best =
            Hit { point: c, triangle: u32::MAX, feature: Feature::Face, dist_sq: f32::INFINITY };
        let consider = |list: &[u32], best: &mut Hit| {
            for &t in list {
                let (p, feature) = tris.closest(t, c);
                let d = (p - c).length_squared();
                if d < best.dist_sq || (d == best.dist_sq && t < best.triangle) {
                    *best = Hit { point: p, triangle: t, feature, dist_sq: d };
                }
            }
        };
        consider(self.triangles_of(v), &mut best);
        for dz in -1i32..=1 {
            for dy in -1i32..=1 {
                for dx in -1i32..=1 {
                    let off = [dx, dy, dz];
                    if off == [0, 0, 0] {
                        continue;
                    }
                    // Distance from the centre to the neighbour's closed box: h/2 per offset axis.
                    let nonzero = off.iter().filter(|&&o| o != 0).count() as f64;
                    let box_dist_sq = (0.25 * h * h * nonzero) as f32;
                    if box_dist_sq > best.dist_sq {
                        continue;
                    }
                    let n = idx.as_ivec3() + glam::IVec3::from(off);
                    if n.min_element() < 0 || n.max_element() >= self.grid.res() as i32 {
                        continue;
                    }
                    if let Some(w) = self.find_cell(n.as_uvec3()) {
                        consider(self.triangles_of(w), &mut best);
                    }
                }
            }
        }
        best
    }
}

/// Calls `emit` for every voxel (grid of resolution `res`) that `keep` accepts and whose closed
/// cube intersects the triangle `tri`, given in grid units (voxel `i` spans `[i, i + 1]`).
pub(crate) fn overlapping_voxels(
    tri: [DVec3; 3],
    res: u32,
    keep: impl Fn(UVec3) -> bool,
    mut emit: impl FnMut(UVec3),
) {
    let lo = tri[0].min(tri[1]).min(tri[2]);
    let hi = tri[0].max(tri[1]).max(tri[2]);
    let top = f64::from(res - 1);
    let first = (lo.ceil() - 1.0).clamp(DVec3::ZERO, DVec3::splat(top)).as_uvec3();
    let last = hi.floor().clamp(DVec3::ZERO, DVec3::splat(top)).as_uvec3();
    let [e0, e1, e2] = [tri[1] - tri[0], tri[2] - tri[1], tri[0] - tri[2]];
    let normal = e0.cross(tri[2] - tri[0]);
    let plane_radius = 0.5 * normal.abs().element_sum();
    for i in first.x..=last.x {
        for j in first.y..=last.y {
            for k in first.z..=last.z {
                let center = DVec3::new(f64::from(i), f64::from(j), f64::from(k)) + 0.5;
                if !keep(UVec3::new(i, j, k)) || (normal.dot(center - tri[0])).abs() > plane_radius
                {
                    continue;
                }
                if triangle_box_overlap(tri.map(|v| v - center), [e0, e1, e2]) {
                    emit(UVec3::new(i, j, k));
                }
            }
        }
    }
}

/// Separating-axis test of a triangle (relative to the box centre) against the box of half
/// size 1/2; the box-face and triangle-plane axes are tested by the caller. Closed: a
/// separating axis must separate strictly.
fn triangle_box_overlap(v: [DVec3; 3], edges: [DVec3; 3]) -> bool {
    let (mn, mx) = (v[0].min(v[1]).min(v[2]), v[0].max(v[1]).max(v[2]));
    if mn.cmpgt(DVec3::splat(0.5)).any() || mx.cmplt(DVec3::splat(-0.5)).any() {
        return false;
    }
    for e in edges {
        for axis in [DVec3::X, DVec3::Y, DVec3::Z] {
            let a = e.cross(axis);
            let p = [a.dot(v[0]), a.dot(v[1]), a.dot(v[2])];
            let (mn, mx) = (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]));
            let rad = 0.5 * a.abs().element_sum();
            if mn > rad || mx < -rad {
                return false;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force: every voxel of the bounding grid against the SAT with all 13 axes.
    fn brute(tri: [DVec3; 3], res: u32) -> Vec<UVec3> {
        let mut out = Vec::new();
        for i in 0..res {
            for j in 0..res {
                for k in 0..res {
                    let c = DVec3::new(f64::from(i), f64::from(j), f64::from(k)) + 0.5;
                    let v = tri.map(|p| p - c);
                    let n = (tri[1] - tri[0]).cross(tri[2] - tri[0]);
                    let plane_ok = n.dot(v[0]).abs() <= 0.5 * n.abs().element_sum();
                    let e = [tri[1] - tri[0], tri[2] - tri[1], tri[0] - tri[2]];
                    if plane_ok && triangle_box_overlap(v, e) {
                        out.push(UVec3::new(i, j, k));
                    }
                }
            }
        }
        out
    }

    #[test]
    fn overlap_matches_brute_force_and_touching_counts() {
        let tris = [
            [DVec3::new(0.3, 0.2, 0.1), DVec3::new(5.7, 1.1, 2.2), DVec3::new(2.2, 6.3, 4.9)],
            // Lies exactly on the grid plane z = 3: both layers touch it.
            [DVec3::new(1.5, 1.5, 3.0), DVec3::new(4.5, 1.5, 3.0), DVec3::new(1.5, 4.5, 3.0)],
            [DVec3::new(2.0, 2.0, 2.0), DVec3::new(2.1, 2.0, 2.0), DVec3::new(2.0, 2.1, 2.05)],
        ];
        for tri in tris {
            let mut fast = Vec::new();
            overlapping_voxels(tri, 8, |_| true, |v| fast.push(v));
            fast.sort_by_key(|v| pack(*v));
            let mut slow = brute(tri, 8);
            slow.sort_by_key(|v| pack(*v));
            assert_eq!(fast, slow);
        }
        let mut on_plane = Vec::new();
        overlapping_voxels(tris[1], 8, |_| true, |v| on_plane.push(v.z));
        assert!(on_plane.contains(&2) && on_plane.contains(&3));
        // The corner voxel (1,1,1) touches the point (2,2,2) only at its corner, and counts.
        let mut at_corner = Vec::new();
        overlapping_voxels(tris[2], 8, |_| true, |v| at_corner.push(v));
        assert!(at_corner.contains(&UVec3::new(1, 1, 1)));
    }
}
