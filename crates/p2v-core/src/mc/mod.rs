//! Sparse marching cubes: a [`Field`] on a sparse set of cells → an indexed, welded triangle
//! mesh with outward triangles (normalized frame).
//!
//! Three passes, the same as the GPU twin: **classify** (case index per cell: bit `c` set when
//! corner `c` is negative; zero counts as outside), **prefix sum** of the triangle counts, and
//! **emit** (each triangle as three grid-edge ids). A grid edge's id is `3 · v + axis` for its
//! lower vertex `v` (index into `field.vertices`), so the cells sharing an edge share its vertex:
//! the output is welded by construction, and with the face-consistent table of [`tables`] it is
//! closed wherever no sign change faces an unmeshed cell. Vertices sit at the linear zero
//! crossing along their edge, computed once per edge from the two vertex values, so every cell
//! sees the same position.
//!
//! Cost `O(C + E)` for `C` cells and `E` crossed edges; parallel, deterministic (triangles in
//! cell order, vertices in edge-id order).

pub mod tables;

use glam::{DVec3, UVec3, Vec3};
use rayon::prelude::*;

use crate::field::Field;
use crate::grid::unpack;
use crate::mesh::TriMesh;
use tables::{EDGE_CORNERS, case_triangles};

/// The case index of a cell from its corner values (bit `c` set when corner `c` is `< 0`).
#[inline]
pub fn cell_case(values: [f32; 8]) -> u8 {
    values.iter().enumerate().fold(0u8, |case, (c, &v)| case | (u8::from(v < 0.0) << c))
}

/// Marching cubes over every cell of `field`; positions in the normalized frame.
pub fn sparse_mc(field: &Field) -> TriMesh {
    // Classify.
    let cases: Vec<u8> = field
        .cell_vertices
        .par_iter()
        .map(|cv| cell_case(cv.map(|v| field.values[v as usize])))
        .collect();
    // Prefix sum of triangle counts.
    let mut offsets = Vec::with_capacity(cases.len() + 1);
    offsets.push(0usize);
    for &case in &cases {
        let last = offsets[offsets.len() - 1];
        offsets.push(last + case_triangles(case).len());
    }
    let total = offsets[cases.len()];
    // Emit triangles as grid-edge ids.
    let mut edge_tris = vec![[0u32; 3]; total];
    let mut slices: Vec<&mut [[u32; 3]]> = Vec::with_capacity(cases.len());
    let mut rest = &mut edge_tris[..];
    for c in 0..cases.len() {
        let (head, tail) = rest.split_at_mut(offsets[c + 1] - offsets[c]);
        slices.push(head);
        rest = tail;
    }
    slices.into_par_iter().enumerate().for_each(|(c, out)| {
        let cv = &field.cell_vertices[c];
        for (slot, tri) in out.iter_mut().zip(case_triangles(cases[c])) {
            *slot = tri.map(|e| {
                let [start, _] = EDGE_CORNERS[e as usize];
                cv[start as usize] * 3 + u32::from(e / 4)
            });
        }
    });
    // Compact the used edges into vertex indices.
    let mut vertex_of_edge = vec![u32::MAX; field.vertices.len() * 3];
    for t in &edge_tris {
        for &e in t {
            vertex_of_edge[e as usize] = 0;
        }
    }
    let mut used_edges = Vec::new();
    for (e, slot) in vertex_of_edge.iter_mut().enumerate() {
        if *slot == 0 {
            *slot = used_edges.len() as u32;
            used_edges.push(e as u32);
        }
    }
    let grid = field.grid;
    let h = grid.h();
    let positions: Vec<Vec3> = used_edges
        .par_iter()
        .map(|&e| {
            let (a, axis) = ((e / 3) as usize, (e % 3) as usize);
            let va = unpack(field.vertices[a]);
            let vb = va + UVec3::AXES[axis];
            let fa = f64::from(field.values[a]);
            let fb = field.vertex(vb).map_or(fa, |b| f64::from(field.values[b]));
            let t = if fa == fb { 0.5 } else { (fa / (fa - fb)).clamp(0.0, 1.0) };
            (grid.vertex_pos(va) + DVec3::AXES[axis] * (t * h)).as_vec3()
        })
        .collect();
    let triangles = edge_tris.par_iter().map(|t| t.map(|e| vertex_of_edge[e as usize])).collect();
    TriMesh { positions, triangles }
}
