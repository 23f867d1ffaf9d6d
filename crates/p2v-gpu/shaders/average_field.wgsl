// The vertex-consistent field of a slab: the sorted cells -> its grid vertices (sorted, as
// p2v-core's 8-way merge `corner_table` lists them) and their values, as p2v-core's
// `field::average_field` (the CPU twin) computes them: the mean of the plane values of the
// covered cells at the vertex (with PreferUnmoved, over the cells whose pivot was not moved
// where any touch it), snapped to zero within ZERO_SNAP·h.
//
// A gather, not a scatter: one invocation per vertex row merges the 4 cell rows around it
// (each cell at z gives the vertices z and z + 1) and reads every vertex's incident cells
// there, in the CPU's corner order. No atomics, no float reductions: every value is written
// once, by one invocation (`count_vertices` first counts the vertices per row; the host scans
// the counts into row starts). The merge also writes each cell's corner vertices (the CPU's
// `cell_vertices`): every (cell, corner) pair belongs to exactly one vertex.
//
// The host table: a vertex whose key it holds takes the table's value, whatever the cells say.
// It holds what the host computed with the CPU's functions: exact values of uncertain
// vertices, crack closing's sign fixes, and the values of vertices that no covered cell
// touches (corners of grown cells only; 0 where the table has none, as on the CPU).
//
// Exactness: the sums here are f32, the CPU's f64, so values differ by up to value_margin.
// Only the snap decides a sign (values below -snap are inside), so a vertex whose magnitude
// lies within value_margin of snap and that the table lacks is listed in `uncertain` (vertex
// index, key, and the info words of its 8 incident cells) for the host to compute with the
// CPU twin and `patch_values` to write.
//
// Prepended: shared/structs.wgsl, shared/grid.wgsl, shared/cells.wgsl.

// Vertices per row, then (scanned by the host) the row starts.
@group(0) @binding(5) var<storage, read_write> vertex_rows: array<u32>;
@group(0) @binding(6) var<storage, read_write> vertex_key: array<vec2<u32>>;
@group(0) @binding(7) var<storage, read_write> vertex_value: array<f32>;
// The vertex of corner k of held cell i: cell_corners[8 i + k].
@group(0) @binding(8) var<storage, read_write> cell_corners: array<u32>;
// Exact values from the host: keys ascending, host_count of them.
@group(0) @binding(9) var<storage, read> host_keys: array<vec2<u32>>;
@group(0) @binding(10) var<storage, read> host_values: array<f32>;
// (vertex index, value bits), count of them.
@group(0) @binding(11) var<storage, read> patches: array<vec2<u32>>;
// Records of UNCERTAIN_WORDS words.
@group(0) @binding(12) var<storage, read_write> uncertain: List;

const UNCERTAIN_WORDS: u32 = 11u;

// The exact value of the vertex with key `key` from the host table, if there.
fn host_value(key: vec2<u32>) -> vec2<u32> {
    var lo = 0u;
    var hi = params.host_count;
    while lo < hi {
        let mid = (lo + hi) / 2u;
        if key_less(host_keys[mid], key) {
            lo = mid + 1u;
        } else {
            hi = mid;
        }
    }
    if lo < params.host_count && all(host_keys[lo] == key) {
        return vec2<u32>(1u, bitcast<u32>(host_values[lo]));
    }
    return vec2<u32>(0u, 0u);
}

struct Merge {
    // Per cell row around the vertex row (k = dx + 2 dy): next cell and row end.
    next: array<u32, 4>,
    end: array<u32, 4>,
}

fn cell_z(i: u32) -> u32 {
    return cell_key[i].x & Z_MASK;
}

// The value of vertex (x, y, z) from the cells `m` points at; records the vertex `index` as
// uncertain when its value is too close to the snap threshold and the host has none, and as
// the corner of each of those cells.
fn vertex_field_value(m: Merge, v: vec3<u32>, index: u32) -> f32 {
    var all_sum = 0.0;
    var all_n = 0u;
    var unmoved_sum = 0.0;
    var unmoved_n = 0u;
    var infos: array<u32, 8>;
    for (var d = 0u; d < 8u; d++) {
        infos[d] = NONE;
        let o = corner_offset(d);
        if v.z < o.z {
            continue;
        }
        let j = merged_cell(m, o.x + 2u * o.y, v.z - o.z);
        if j == NONE {
            continue;
        }
        cell_corners[8u * j + d] = index;
        let info = cell_info[j];
        if (info & INFO_COVERED) == 0u {
            continue;
        }
        infos[d] = info;
        let plane = cell_plane[j];
        let value = plane.w + params.h * dot(vec3<f32>(o) - 0.5, plane.xyz);
        all_sum += value;
        all_n++;
        if (info & INFO_MOVED) == 0u {
            unmoved_sum += value;
            unmoved_n++;
        }
    }
    let key = key_pack(v);
    let host = host_value(key);
    if host.x == 1u {
        return bitcast<f32>(host.y);
    }
    if all_n == 0u {
        return 0.0;
    }
    var mean = all_sum / f32(all_n);
    if (params.flags & 1u) == 0u && unmoved_n > 0u {
        mean = unmoved_sum / f32(unmoved_n);
    }
    if abs(abs(mean) - params.snap) <= params.value_margin {
        let slot = atomicAdd(&uncertain.count, 1u);
        if slot < params.capacity {
            let w = slot * UNCERTAIN_WORDS;
            uncertain.items[w] = index;
            uncertain.items[w + 1u] = key.x;
            uncertain.items[w + 2u] = key.y;
            for (var d = 0u; d < 8u; d++) {
                uncertain.items[w + 3u + d] = infos[d];
            }
        }
    }
    if abs(mean) < params.snap {
        return 0.0;
    }
    return mean;
}

// The cell of row k (of `m`) at z, or NONE.
fn merged_cell(m: Merge, k: u32, z: u32) -> u32 {
    var j = m.next[k];
    if j < m.end[k] && cell_z(j) != z {
        j++;
    }
    if j >= m.end[k] || cell_z(j) != z {
        return NONE;
    }
    return j;
}

// Merges the cell rows around vertex row `vrow`; writes its vertices from `out` on when
// `write`, and returns how many there are.
fn merge_row(vrow: u32, write: bool, out: u32) -> u32 {
    let r = params.res;
    let x = params.vertex_x0 + vrow / (r + 1u);
    let y = vrow % (r + 1u);
    var m: Merge;
    for (var k = 0u; k < 4u; k++) {
        let c = vec3<i32>(i32(x) - i32(k & 1u), i32(y) - i32(k >> 1u), 0);
        m.next[k] = 0u;
        m.end[k] = 0u;
        if holds_cell(c) {
            let row = cell_row(vec3<u32>(c));
            m.next[k] = rows[row];
            m.end[k] = rows[row + 1u];
        }
    }
    var n = 0u;
    // The last vertex z emitted, plus one (0: none yet).
    var after = 0u;
    loop {
        var z = NONE;
        for (var k = 0u; k < 4u; k++) {
            // Skip cells whose vertices z and z + 1 are all below `after`.
            while m.next[k] < m.end[k] && cell_z(m.next[k]) + 1u < after {
                m.next[k]++;
            }
            if m.next[k] < m.end[k] {
                z = min(z, max(cell_z(m.next[k]), after));
            }
        }
        if z == NONE {
            break;
        }
        if write {
            let v = vec3<u32>(x, y, z);
            vertex_key[out + n] = key_pack(v);
            vertex_value[out + n] = vertex_field_value(m, v, out + n);
        }
        n++;
        after = z + 1u;
    }
    return n;
}

@compute @workgroup_size(64)
fn count_vertices(@builtin(global_invocation_id) gid: vec3<u32>,
                  @builtin(num_workgroups) groups: vec3<u32>) {
    let vrow = item_of(gid, groups, WG);
    if vrow < params.count {
        vertex_rows[vrow] = merge_row(vrow, false, 0u);
    }
}

@compute @workgroup_size(64)
fn write_vertices(@builtin(global_invocation_id) gid: vec3<u32>,
                  @builtin(num_workgroups) groups: vec3<u32>) {
    let vrow = item_of(gid, groups, WG);
    if vrow < params.count {
        merge_row(vrow, true, vertex_rows[vrow]);
    }
}

@compute @workgroup_size(64)
fn patch_values(@builtin(global_invocation_id) gid: vec3<u32>,
                @builtin(num_workgroups) groups: vec3<u32>) {
    let p = item_of(gid, groups, WG);
    if p < params.count {
        vertex_value[patches[p].x] = bitcast<f32>(patches[p].y);
    }
}
