// The sorted cells of a slab (read-only), written by lift_cells.wgsl: per cell row, the cells
// with ascending z from rows[row] to rows[row + 1].

@group(0) @binding(1) var<storage, read> rows: array<u32>;
@group(0) @binding(2) var<storage, read> cell_key: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read> cell_info: array<u32>;
@group(0) @binding(4) var<storage, read> cell_plane: array<vec4<f32>>;

// Index of cell `c` of the slab, or NONE; binary search in its row.
fn find_cell(c: vec3<u32>) -> u32 {
    let row = cell_row(c);
    var lo = rows[row];
    let end = rows[row + 1u];
    var hi = end;
    while lo < hi {
        let mid = (lo + hi) / 2u;
        if (cell_key[mid].x & Z_MASK) < c.z {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    if lo < end && (cell_key[lo].x & Z_MASK) == c.z {
        return lo;
    }
    return NONE;
}
