// Sparse marching cubes, classify: every cell the slab owns -> its case (bit k set when corner
// k is negative; zero is outside) and its triangle count from the face-consistent table of
// p2v-core's `mc::tables`, as `mc::mc_classify` (the CPU twin) computes the cases. The host
// scans the counts into each cell's first triangle.
//
// Prepended: shared/structs.wgsl, shared/grid.wgsl, shared/vertices.wgsl.

// p2v-core's `mc::tables::flat_table()`: 257 offsets into the edge triples, then the edges
// (one per word); then the start corner and the axis of each of the 12 cell edges.
@group(0) @binding(9) var<storage, read> table: array<u32>;
// Triangles per owned cell, then (scanned) each cell's first triangle.
@group(0) @binding(10) var<storage, read_write> triangle_counts: array<u32>;

@compute @workgroup_size(64)
fn mc_classify(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) groups: vec3<u32>) {
    let i = item_of(gid, groups, WG);
    if i >= params.count {
        return;
    }
    let case_index = cell_case(params.base + i);
    triangle_counts[i] = (table[case_index + 1u] - table[case_index]) / 3u;
}
