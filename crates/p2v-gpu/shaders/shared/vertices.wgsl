// The field of a slab (read-only), written by average_field.wgsl: per vertex row, the vertices
// with ascending z from vertex_rows[row] to vertex_rows[row + 1], their values, and the vertex
// index of every corner of every cell the slab owns (cell_corners[8 * cell + corner]).

@group(0) @binding(5) var<storage, read> vertex_rows: array<u32>;
@group(0) @binding(6) var<storage, read> vertex_key: array<vec2<u32>>;
@group(0) @binding(7) var<storage, read> vertex_value: array<f32>;
@group(0) @binding(8) var<storage, read> cell_corners: array<u32>;

// Index of grid vertex `v` of the slab, or NONE; binary search in its row.
fn find_vertex(v: vec3<u32>) -> u32 {
    let row = vertex_row(v);
    var lo = vertex_rows[row];
    let end = vertex_rows[row + 1u];
    var hi = end;
    while lo < hi {
        let mid = (lo + hi) / 2u;
        if (vertex_key[mid].x & Z_MASK) < v.z {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    if lo < end && (vertex_key[lo].x & Z_MASK) == v.z {
        return lo;
    }
    return NONE;
}

// Bit k set when corner k of owned cell `cell` is inside (value < 0).
fn cell_case(cell: u32) -> u32 {
    var case_index = 0u;
    for (var k = 0u; k < 8u; k++) {
        if vertex_value[cell_corners[8u * cell + k]] < 0.0 {
            case_index |= 1u << k;
        }
    }
    return case_index;
}
