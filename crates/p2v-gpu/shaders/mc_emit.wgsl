// Sparse marching cubes, emit: every cell the slab owns -> its triangles as three grid-edge ids
// `3 · v + axis` (v: the slab's index of the edge's lower vertex), at the cell's first
// triangle, as p2v-core's `mc::mc_emit` (the CPU twin) writes them; marks every used edge.
//
// Prepended: shared/structs.wgsl, shared/grid.wgsl, shared/vertices.wgsl.

const TABLE_EDGES: u32 = 257u;

@group(0) @binding(9) var<storage, read> table: array<u32>;
// Each owned cell's first triangle (the scanned counts of mc_classify.wgsl).
@group(0) @binding(10) var<storage, read> first_triangle: array<u32>;
@group(0) @binding(11) var<storage, read_write> triangle_edges: array<u32>;
// 1 per used edge id (then scanned by the host into vertex indices).
@group(0) @binding(12) var<storage, read_write> edge_used: array<u32>;

@compute @workgroup_size(64)
fn mc_emit(@builtin(global_invocation_id) gid: vec3<u32>,
           @builtin(num_workgroups) groups: vec3<u32>) {
    let i = item_of(gid, groups, WG);
    if i >= params.count {
        return;
    }
    let cell = params.base + i;
    let case_index = cell_case(cell);
    let starts = TABLE_EDGES + table[256u];
    var out = first_triangle[i];
    for (var e = table[case_index]; e < table[case_index + 1u]; e += 3u) {
        for (var j = 0u; j < 3u; j++) {
            let edge = table[TABLE_EDGES + e + j];
            let corner = cell_corners[8u * cell + table[starts + edge]];
            let id = corner * 3u + table[starts + 12u + edge];
            triangle_edges[3u * out + j] = id;
            edge_used[id] = 1u;
        }
        out++;
    }
}
