// Sparse marching cubes, vertices: the used grid edges of a slab -> one mesh vertex each, in
// edge-id order, at the linear zero crossing of the field along the edge, as p2v-core's
// `mc::mc_vertices` (the CPU twin) places them; then the triangles' edge ids become vertex
// indices. Positions in the normalized frame.
//
// Prepended: shared/structs.wgsl, shared/grid.wgsl, shared/vertices.wgsl.

// The scanned used-edge marks of mc_emit.wgsl: edge e is vertex edge_index[e] when
// edge_index[e + 1] > edge_index[e].
@group(0) @binding(9) var<storage, read> edge_index: array<u32>;
// Three words per vertex.
@group(0) @binding(10) var<storage, read_write> positions: array<f32>;
// The edge id of every vertex (for welding slabs on the host).
@group(0) @binding(11) var<storage, read_write> vertex_edges: array<u32>;
@group(0) @binding(12) var<storage, read_write> triangle_edges: array<u32>;

@compute @workgroup_size(64)
fn mc_positions(@builtin(global_invocation_id) gid: vec3<u32>,
                @builtin(num_workgroups) groups: vec3<u32>) {
    let e = item_of(gid, groups, WG);
    if e >= params.count || edge_index[e + 1u] == edge_index[e] {
        return;
    }
    let a = e / 3u;
    let axis = e % 3u;
    let va = key_unpack(vertex_key[a]);
    var vb = va;
    vb[axis] += 1u;
    let fa = vertex_value[a];
    var fb = fa;
    let b = find_vertex(vb);
    if b != NONE {
        fb = vertex_value[b];
    }
    var t = 0.5;
    if fa != fb {
        t = clamp(fa / (fa - fb), 0.0, 1.0);
    }
    var p = vec3<f32>(va) * params.h - 0.5;
    p[axis] += t * params.h;
    let out = edge_index[e];
    positions[3u * out] = p.x;
    positions[3u * out + 1u] = p.y;
    positions[3u * out + 2u] = p.z;
    vertex_edges[out] = e;
}

@compute @workgroup_size(64)
fn mc_remap(@builtin(global_invocation_id) gid: vec3<u32>,
            @builtin(num_workgroups) groups: vec3<u32>) {
    let j = item_of(gid, groups, WG);
    if j < params.count {
        triangle_edges[j] = edge_index[triangle_edges[j]];
    }
}
