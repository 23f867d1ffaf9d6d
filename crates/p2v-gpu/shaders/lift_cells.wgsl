// Lifting, per decode cell: token planes -> the decode cells of a slab, sorted by key, each
// with its plane (unit normal and value at the cell centre), as p2v-core's `lift::lift_cells`
// (the CPU twin) computes them. A token of factor m covers m³ decode cells, all with its
// normal; a cell's value is the plane's value at the cell's centre.
//
// Sorting without a global sort: `count_cells` counts the cells of every cell row (atomics),
// the host scans the counts into row starts, `scatter_cells` appends every cell to its row in
// any order (atomic cursors), and `sort_rows` puts each cell at its rank within its row (the
// number of cells of the row with a smaller z): rows are short, ranks are unique, so the
// result is the CPU's key order whatever the scheduling. Two cells with the same key (two
// tokens covering one cell) raise `status[0]`, and the host reports the CPU's error.
//
// `count_extra` and `scatter_extra` add cells without a token (crack closing's grown cells).
//
// Prepended: shared/structs.wgsl, shared/grid.wgsl.

// Window: token planes base..base + count.
@group(0) @binding(1) var<storage, read> planes: array<TokenPlane>;
// Keys of cells without a token, count of them.
@group(0) @binding(2) var<storage, read> extra: array<vec2<u32>>;
// Cells per row, then (scanned by the host) the row starts.
@group(0) @binding(3) var<storage, read_write> rows: array<atomic<u32>>;
// Next free slot per row; starts as a copy of the row starts.
@group(0) @binding(4) var<storage, read_write> cursor: array<atomic<u32>>;
@group(0) @binding(5) var<storage, read_write> tmp_key: array<vec2<u32>>;
@group(0) @binding(6) var<storage, read_write> tmp_info: array<u32>;
@group(0) @binding(7) var<storage, read_write> tmp_plane: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read_write> cell_key: array<vec2<u32>>;
@group(0) @binding(9) var<storage, read_write> cell_info: array<u32>;
@group(0) @binding(10) var<storage, read_write> cell_plane: array<vec4<f32>>;
// [0]: cells that share a key.
@group(0) @binding(11) var<storage, read_write> status: array<atomic<u32>>;

// Visits the decode cells of token plane t that lie in the slab's held planes; `scatter`
// writes them, else they are counted.
fn expand(t: u32, scatter: bool) {
    let plane = planes[t];
    if (plane.flags & PLANE_VALID) == 0u {
        return;
    }
    let m = plane.flags & PLANE_FACTOR;
    let base = plane.cell * m;
    var info = ((params.base + t) & INFO_TOKEN) | INFO_COVERED;
    if (plane.flags & PLANE_MOVED) != 0u {
        info |= INFO_MOVED;
    }
    // Offset of the fine centre from the coarse centre, in fine cells, is local + 0.5 - m/2.
    let half = 0.5 * f32(m) - 0.5;
    for (var a = 0u; a < m; a++) {
        let x = base.x + a;
        if x < params.cell_x0 || x >= params.cell_x1 {
            continue;
        }
        for (var b = 0u; b < m; b++) {
            for (var c = 0u; c < m; c++) {
                let fine = vec3<u32>(x, base.y + b, base.z + c);
                let row = cell_row(fine);
                if !scatter {
                    atomicAdd(&rows[row], 1u);
                    continue;
                }
                let offset = (vec3<f32>(f32(a), f32(b), f32(c)) - half) * params.h;
                let value = dot(offset, plane.normal) + plane.center_value;
                let slot = atomicAdd(&cursor[row], 1u);
                tmp_key[slot] = key_pack(fine);
                tmp_info[slot] = info;
                tmp_plane[slot] = vec4<f32>(plane.normal, value);
            }
        }
    }
}

@compute @workgroup_size(64)
fn count_cells(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) groups: vec3<u32>) {
    let t = item_of(gid, groups, WG);
    if t < params.count {
        expand(t, false);
    }
}

@compute @workgroup_size(64)
fn scatter_cells(@builtin(global_invocation_id) gid: vec3<u32>,
                 @builtin(num_workgroups) groups: vec3<u32>) {
    let t = item_of(gid, groups, WG);
    if t < params.count {
        expand(t, true);
    }
}

@compute @workgroup_size(64)
fn count_extra(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) groups: vec3<u32>) {
    let e = item_of(gid, groups, WG);
    if e < params.count {
        atomicAdd(&rows[cell_row(key_unpack(extra[e]))], 1u);
    }
}

@compute @workgroup_size(64)
fn scatter_extra(@builtin(global_invocation_id) gid: vec3<u32>,
                 @builtin(num_workgroups) groups: vec3<u32>) {
    let e = item_of(gid, groups, WG);
    if e >= params.count {
        return;
    }
    let slot = atomicAdd(&cursor[cell_row(key_unpack(extra[e]))], 1u);
    tmp_key[slot] = extra[e];
    tmp_info[slot] = INFO_TOKEN;
    tmp_plane[slot] = vec4<f32>(0.0);
}

@compute @workgroup_size(64)
fn sort_rows(@builtin(global_invocation_id) gid: vec3<u32>,
             @builtin(num_workgroups) groups: vec3<u32>) {
    let i = item_of(gid, groups, WG);
    if i >= params.count {
        return;
    }
    let key = tmp_key[i];
    let z = key.x & Z_MASK;
    let row = cell_row(key_unpack(key));
    let start = atomicLoad(&rows[row]);
    let end = atomicLoad(&rows[row + 1u]);
    var rank = 0u;
    for (var j = start; j < end; j++) {
        let zj = tmp_key[j].x & Z_MASK;
        if zj < z {
            rank++;
        } else if zj == z && j != i {
            atomicAdd(&status[0], 1u);
        }
    }
    cell_key[start + rank] = key;
    cell_info[start + rank] = tmp_info[i];
    cell_plane[start + rank] = tmp_plane[i];
}
