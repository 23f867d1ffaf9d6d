// Exclusive prefix sum of u32 counts, in place: row counts into row starts, triangle counts
// into first triangles, used-edge marks into vertex indices. CPU twin: p2v-core's
// `mc::exclusive_scan` (`mc::triangle_offsets` runs it over triangle counts; p2v-gpu's
// `exclusive_scan_matches_its_cpu_twin` checks the two agree).
//
// Blocks of BLOCK items: `scan_blocks` scans each block in workgroup memory and writes its
// total to `sums`; the host scans `sums` the same way (recursively, one level per 1024× fewer
// items) and `add_sums` adds each block's offset. With one more item than counts (a zero), the
// last item becomes the total.
//
// Prepended: shared/structs.wgsl, shared/grid.wgsl.

const SCAN_WG: u32 = 256u;
const PER_THREAD: u32 = 4u;
const BLOCK: u32 = 1024u;

@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read_write> sums: array<u32>;

var<workgroup> partial: array<u32, SCAN_WG>;

@compute @workgroup_size(256)
fn scan_blocks(@builtin(local_invocation_id) lid: vec3<u32>,
               @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) groups: vec3<u32>) {
    let block = wid.x + wid.y * groups.x;
    let first = block * BLOCK + lid.x * PER_THREAD;
    var local_items: array<u32, PER_THREAD>;
    var total = 0u;
    for (var k = 0u; k < PER_THREAD; k++) {
        var x = 0u;
        if first + k < params.count {
            x = data[first + k];
        }
        local_items[k] = total;
        total += x;
    }
    partial[lid.x] = total;
    workgroupBarrier();
    // Hillis–Steele inclusive scan of the per-thread totals.
    for (var step = 1u; step < SCAN_WG; step *= 2u) {
        var add = 0u;
        if lid.x >= step {
            add = partial[lid.x - step];
        }
        workgroupBarrier();
        partial[lid.x] += add;
        workgroupBarrier();
    }
    let before = partial[lid.x] - total;
    for (var k = 0u; k < PER_THREAD; k++) {
        if first + k < params.count {
            data[first + k] = before + local_items[k];
        }
    }
    if lid.x == SCAN_WG - 1u && block * BLOCK < params.count {
        sums[block] = partial[lid.x];
    }
}

@compute @workgroup_size(256)
fn add_sums(@builtin(local_invocation_id) lid: vec3<u32>,
            @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(num_workgroups) groups: vec3<u32>) {
    let block = wid.x + wid.y * groups.x;
    let first = block * BLOCK + lid.x * PER_THREAD;
    let offset = sums[block];
    for (var k = 0u; k < PER_THREAD; k++) {
        if first + k < params.count {
            data[first + k] += offset;
        }
    }
}
