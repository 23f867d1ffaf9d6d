// Shared by every stage: the dispatch parameters' binding, the item index of a dispatch, and the packed
// grid keys of p2v-core's `grid.rs` (`i << 42 | j << 21 | k` as two u32 words, low word first,
// so that a key buffer reads back as `u64`s).
//
// A slab is the range of x-planes one pass works on: it owns the cell planes
// [own_x0, own_x1), holds the cell planes [cell_x0, cell_x1) (one plane of halo each side) and
// the vertex planes [vertex_x0, vertex_x1). Cell row (x, y) of the slab is
// (x - cell_x0) * res + y; vertex row (x, y) is (x - vertex_x0) * (res + 1) + y.

@group(0) @binding(0) var<uniform> params: Params;

// Invocations per workgroup of every stage but exclusive_scan.wgsl.
const WG: u32 = 64u;
const NONE: u32 = 0xffffffffu;
const Z_MASK: u32 = 0x1fffffu;

// Cell info word: the token index, and flags.
const INFO_TOKEN: u32 = 0x3fffffffu;
const INFO_MOVED: u32 = 0x40000000u;
const INFO_COVERED: u32 = 0x80000000u;

// The item of invocation `gid` in a dispatch of `groups` workgroups of `width` invocations laid
// out in two dimensions (one dimension holds at most 65535 workgroups).
fn item_of(gid: vec3<u32>, groups: vec3<u32>, width: u32) -> u32 {
    return gid.x + gid.y * groups.x * width;
}

fn key_pack(c: vec3<u32>) -> vec2<u32> {
    return vec2<u32>((c.y << 21u) | c.z, (c.x << 10u) | (c.y >> 11u));
}

fn key_unpack(k: vec2<u32>) -> vec3<u32> {
    return vec3<u32>(k.y >> 10u, ((k.y & 0x3ffu) << 11u) | (k.x >> 21u), k.x & Z_MASK);
}

fn key_less(a: vec2<u32>, b: vec2<u32>) -> bool {
    return a.y < b.y || (a.y == b.y && a.x < b.x);
}

fn cell_row(c: vec3<u32>) -> u32 {
    return (c.x - params.cell_x0) * params.res + c.y;
}

fn vertex_row(v: vec3<u32>) -> u32 {
    return (v.x - params.vertex_x0) * (params.res + 1u) + v.y;
}

// Offset of cell corner `c` in grid units (p2v-core's CORNER_OFFSETS).
fn corner_offset(c: u32) -> vec3<u32> {
    return vec3<u32>(c & 1u, (c >> 1u) & 1u, c >> 2u);
}

// Whether the slab holds cell `c` (signed, may lie outside the grid).
fn holds_cell(c: vec3<i32>) -> bool {
    let r = i32(params.res);
    return all(c >= vec3<i32>(0)) && c.y < r && c.z < r && c.x >= i32(params.cell_x0)
        && c.x < i32(params.cell_x1);
}
