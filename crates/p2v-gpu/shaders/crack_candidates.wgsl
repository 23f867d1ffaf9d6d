// Crack closing's first round: every cell the slab owns -> the cells across its sign-changing
// faces that are not meshed, as p2v-core's `field::crack_candidates` (the CPU twin) finds
// them. A face changes sign when some but not all of its 4 corners are negative; face
// (axis a, side s) holds the corners whose bit a is s, and its neighbour lies one cell along
// ±a. The list is unordered and may repeat a cell: the host sorts it and drops repeats, and
// runs the further rounds (few cells) on the CPU.
//
// Prepended: shared/structs.wgsl, shared/grid.wgsl, shared/cells.wgsl, shared/vertices.wgsl.

// Candidate keys, two words each.
@group(0) @binding(9) var<storage, read_write> candidates: List;

@compute @workgroup_size(64)
fn crack_candidates(@builtin(global_invocation_id) gid: vec3<u32>,
                    @builtin(num_workgroups) groups: vec3<u32>) {
    let i = item_of(gid, groups, WG);
    if i >= params.count {
        return;
    }
    let cell = params.base + i;
    let c = key_unpack(cell_key[cell]);
    let case_index = cell_case(cell);
    for (var face = 0u; face < 6u; face++) {
        let axis = face / 2u;
        let side = face % 2u;
        var negative = 0u;
        for (var k = 0u; k < 8u; k++) {
            if ((k >> axis) & 1u) == side && ((case_index >> k) & 1u) == 1u {
                negative++;
            }
        }
        if negative == 0u || negative == 4u {
            continue;
        }
        var n = vec3<i32>(c);
        n[axis] += select(-1, 1, side == 1u);
        let r = i32(params.res);
        if any(n < vec3<i32>(0)) || any(n >= vec3<i32>(r)) {
            continue;
        }
        if find_cell(vec3<u32>(n)) != NONE {
            continue;
        }
        let slot = atomicAdd(&candidates.count, 1u);
        if slot < params.capacity {
            let key = key_pack(vec3<u32>(n));
            candidates.items[2u * slot] = key.x;
            candidates.items[2u * slot + 1u] = key.y;
        }
    }
}
