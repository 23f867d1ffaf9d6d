//! Sparse marching cubes: a [`Field`] on a sparse set of cells → an indexed, welded triangle
//! mesh with outward triangles (normalized frame).
//!
//! Three passes, the same as the GPU twin: **classify** ([`mc_classify`]: case index per cell,
//! bit `c` set when corner `c` is negative; zero counts as outside), **prefix sum** of the
//! triangle counts ([`triangle_offsets`], an [`exclusive_scan`]), and **emit** ([`mc_emit`]: each triangle as three
//! grid-edge ids), then [`mc_vertices`] welds; `p2v-gpu` runs them as `shaders/mc_*.wgsl`. A grid edge's id is `3 · v + axis` for its
//! lower vertex `v` (index into `field.vertices`), so the cells sharing an edge share its vertex:
//! the output is welded by construction, and with the face-consistent table of [`crate::decode::cube`] it is
//! closed wherever no sign change faces an unmeshed cell. Vertices sit at the linear zero
//! crossing along their edge, computed once per edge from the two vertex values, so every cell
//! sees the same position.
//!
//! Cost `O(C + E)` for `C` cells and `E` crossed edges; parallel, deterministic (triangles in
//! cell order, vertices in edge-id order).

use glam::{DVec3, UVec3, Vec3};
use rayon::prelude::*;

use crate::decode::cube::{EDGE_CORNERS, case_triangles, cell_case};
use crate::decode::field::Field;
use crate::geom::grid::{pack, unpack};
use crate::geom::mesh::TriMesh;

/// The output of [`sparse_mc`]: the mesh and, per triangle, the index of its cell in the field.
#[derive(Debug, Clone, Default)]
pub struct McMesh {
    /// Welded triangles, normalized frame.
    pub mesh: TriMesh,
    /// `field.cells` index of each triangle's cell.
    pub triangle_cells: Vec<u32>,
}

/// Marching cubes over every cell of `field`; positions in the normalized frame.
pub fn sparse_mc(field: &Field) -> McMesh {
    let cases = mc_classify(field);
    let offsets = triangle_offsets(&cases);
    let edge_tris = mc_emit(field, &cases, &offsets);
    let mesh = mc_vertices(field, &edge_tris);
    let mut triangle_cells = vec![0u32; offsets[cases.len()]];
    for_cell_chunks(&mut triangle_cells, &offsets, |cells, out| {
        let first = offsets[cells.start];
        for c in cells {
            out[offsets[c] - first..offsets[c + 1] - first].fill(c as u32);
        }
    });
    McMesh { mesh, triangle_cells }
}

/// Classify: the case of every cell of `field` ([`cell_case`]). CPU twin of
/// `shaders/mc_classify.wgsl`.
pub fn mc_classify(field: &Field) -> Vec<u8> {
    field
        .cell_vertices
        .par_iter()
        .map(|cv| cell_case(cv.map(|v| field.values[v as usize])))
        .collect()
}

/// The exclusive prefix sum ([`exclusive_scan`]) of the triangle counts of `cases`: cell `c`
/// emits triangles `offsets[c]..offsets[c + 1]`; `offsets` has one entry more than `cases`.
pub fn triangle_offsets(cases: &[u8]) -> Vec<usize> {
    let mut offsets: Vec<usize> =
        cases.iter().map(|&case| case_triangles(case).len()).chain([0]).collect();
    exclusive_scan(&mut offsets);
    offsets
}

/// Replaces `data` in place by its exclusive prefix sums: item `i` becomes the sum of the
/// items before it. With a zero appended to the counts, the last item becomes their total.
/// CPU twin of `shaders/exclusive_scan.wgsl`, which the GPU decoder uses for every prefix sum
/// (row starts, first triangles, vertex indices).
pub fn exclusive_scan<T: Copy + Default + std::ops::AddAssign>(data: &mut [T]) {
    let mut sum = T::default();
    for item in data {
        let count = *item;
        *item = sum;
        sum += count;
    }
}

/// Emit: every cell's triangles as three grid-edge ids `3 · v + axis` (module docs), in cell
/// order, at the [`triangle_offsets`] of `cases`. CPU twin of `shaders/mc_emit.wgsl`.
pub fn mc_emit(field: &Field, cases: &[u8], offsets: &[usize]) -> Vec<[u32; 3]> {
    let mut edge_tris = vec![[0u32; 3]; offsets[cases.len()]];
    for_cell_chunks(&mut edge_tris, offsets, |cells, out| {
        let mut out = out.iter_mut();
        for c in cells {
            let cv = &field.cell_vertices[c];
            // The triangles first: `zip` takes a slot only for a triangle.
            for (tri, slot) in case_triangles(cases[c]).iter().zip(out.by_ref()) {
                *slot = tri.map(|e| {
                    let [start, _] = EDGE_CORNERS[e as usize];
                    cv[start as usize] * 3 + u32::from(e / 4)
                });
            }
        }
    });
    edge_tris
}

/// Runs `f` in parallel over chunks of consecutive cells, each with its part of `out`, which
/// holds `offsets[c + 1] - offsets[c]` items for cell `c`.
fn for_cell_chunks<T: Send>(
    out: &mut [T],
    offsets: &[usize],
    f: impl Fn(std::ops::Range<usize>, &mut [T]) + Sync,
) {
    const CELLS_PER_CHUNK: usize = 8192;
    let cells = offsets.len() - 1;
    let mut parts = Vec::with_capacity(cells.div_ceil(CELLS_PER_CHUNK));
    let mut rest = out;
    for start in (0..cells).step_by(CELLS_PER_CHUNK) {
        let end = (start + CELLS_PER_CHUNK).min(cells);
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(offsets[end] - offsets[start]);
        parts.push((start..end, head));
        rest = tail;
    }
    parts.into_par_iter().for_each(|(cells, out)| f(cells, out));
}

/// The welded mesh of the grid-edge triangles `edge_tris` ([`mc_emit`]): one vertex per used
/// grid edge, in edge-id order, at the linear zero crossing of the field along it. CPU twin of
/// `shaders/mc_vertices.wgsl`.
pub fn mc_vertices(field: &Field, edge_tris: &[[u32; 3]]) -> TriMesh {
    // The used edges as a bit set (a few hundred kilobytes: it stays in cache), and each used
    // edge's vertex index as its rank among them.
    let mut used = vec![0u64; (field.vertices.len() * 3).div_ceil(64)];
    for t in edge_tris {
        for &e in t {
            used[e as usize / 64] |= 1 << (e % 64);
        }
    }
    let mut rank = Vec::with_capacity(used.len());
    let mut total = 0u32;
    for &word in &used {
        rank.push(total);
        total += word.count_ones();
    }
    let rank_of = |e: u32| {
        let (w, bit) = (e as usize / 64, e % 64);
        rank[w] + (used[w] & ((1u64 << bit) - 1)).count_ones()
    };
    let mut used_edges = Vec::with_capacity(total as usize);
    for (w, &word) in used.iter().enumerate() {
        let mut bits = word;
        while bits != 0 {
            used_edges.push((w * 64) as u32 + bits.trailing_zeros());
            bits &= bits - 1;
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
            // Vertices are sorted: the next one along z, when the field has it, is next.
            let b = match field.vertices.get(a + 1) {
                Some(&k) if axis == 2 && k == pack(vb) => Some(a + 1),
                _ => field.vertex(vb),
            };
            let fa = f64::from(field.values[a]);
            let fb = b.map_or(fa, |b| f64::from(field.values[b]));
            let t = if fa == fb { 0.5 } else { (fa / (fa - fb)).clamp(0.0, 1.0) };
            (grid.vertex_pos(va) + DVec3::AXES[axis] * (t * h)).as_vec3()
        })
        .collect();
    let triangles = edge_tris.par_iter().map(|t| t.map(rank_of)).collect();
    TriMesh { positions, triangles }
}

/// Drops the connected components of `mc` that have no triangle in a covered cell of `field`:
/// crack growth extrapolates values into cells without data, and a surface piece that lies
/// wholly in such cells (a speck beside a sharp edge) has nothing behind it. The decoder does
/// not call it (no step deletes triangles after marching cubes there, see
/// [`crate::decode::label`]); the exact-SDF baseline ([`crate::eval::grid_sdf`]) does, whose
/// growth rounds can leave such pieces. Returns the mesh and the number of components dropped.
/// Cost `O(T α(T))`.
pub fn drop_unsupported(mc: &McMesh, field: &Field) -> (TriMesh, usize) {
    drop_unsupported_triangles(&mc.mesh, |t| field.covered[mc.triangle_cells[t] as usize])
}

/// [`drop_unsupported`] for a mesh whose triangle `t` lies in a covered cell where
/// `covered(t)`.
pub fn drop_unsupported_triangles(
    mesh: &TriMesh,
    covered: impl Fn(usize) -> bool,
) -> (TriMesh, usize) {
    let mut parent: Vec<u32> = (0..mesh.positions.len() as u32).collect();
    fn root(parent: &mut [u32], mut x: u32) -> u32 {
        while parent[x as usize] != x {
            parent[x as usize] = parent[parent[x as usize] as usize];
            x = parent[x as usize];
        }
        x
    }
    for t in &mesh.triangles {
        let a = root(&mut parent, t[0]);
        for &v in &t[1..] {
            let b = root(&mut parent, v);
            if a != b {
                parent[b as usize] = a;
            }
        }
    }
    let mut supported = vec![false; mesh.positions.len()];
    let mut roots = vec![false; mesh.positions.len()];
    for (i, t) in mesh.triangles.iter().enumerate() {
        let r = root(&mut parent, t[0]) as usize;
        roots[r] = true;
        supported[r] |= covered(i);
    }
    let dropped = (0..roots.len()).filter(|&r| roots[r] && !supported[r]).count();
    if dropped == 0 {
        return (mesh.clone(), 0);
    }
    let keep: Vec<bool> =
        mesh.triangles.iter().map(|t| supported[root(&mut parent, t[0]) as usize]).collect();
    let mut new_index = vec![u32::MAX; mesh.positions.len()];
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    for (t, _) in mesh.triangles.iter().zip(&keep).filter(|(_, k)| **k) {
        triangles.push(t.map(|v| {
            if new_index[v as usize] == u32::MAX {
                new_index[v as usize] = positions.len() as u32;
                positions.push(mesh.positions[v as usize]);
            }
            new_index[v as usize]
        }));
    }
    (TriMesh { positions, triangles }, dropped)
}
