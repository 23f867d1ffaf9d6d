// The structs and flags that cross between the host and the stages, prepended to every stage.
// Each struct that the host writes or reads has a `#[repr(C)]` mirror of the name in
// brackets in crates/p2v-gpu/src/shaders.rs; a test there compares every member's name and
// offset and every struct's size, read from this file by naga, so the two cannot drift.

// Dispatch parameters of every stage (`Params`).
struct Params {
    // Decode grid resolution R.
    res: u32,
    cell_x0: u32,
    cell_x1: u32,
    own_x0: u32,
    own_x1: u32,
    vertex_x0: u32,
    vertex_x1: u32,
    // Items of this dispatch.
    count: u32,
    // Index of the first item in the buffers bound (a window into a larger buffer).
    base: u32,
    // Capacity of the append list bound to the dispatch.
    capacity: u32,
    // Bit 0: plain averaging (every plane at a vertex, moved or not).
    flags: u32,
    // Entries of the host table of exact vertex values.
    host_count: u32,
    // Decode cell size h.
    h: f32,
    // ZERO_SNAP * h: values closer to zero become zero.
    snap: f32,
    // Largest difference between this device's vertex values and the CPU's.
    value_margin: f32,
    // Decisions closer than this fraction of the level's h go to the CPU.
    token_margin: f32,
    // Feasibility margins of the encoder, fractions of the level's h.
    wall_eps: f32,
    center_eps: f32,
    pad0: u32,
    pad1: u32,
}

// One token level (`GpuLevel`).
struct Level {
    res: u32,
    // Decode cells per voxel edge.
    factor: u32,
    h: f32,
    // First entry of this level in `level_table`.
    table: u32,
}

// One token (`GpuToken`).
struct Token {
    pivot: vec3<f32>,
    // Bit 0: negative sign; bits 8..16: level index.
    code: u32,
}

// The plane of one token (`GpuTokenPlane`).
struct TokenPlane {
    normal: vec3<f32>,
    center_value: f32,
    cell: vec3<u32>,
    // Bits 0..16: factor; PLANE_* flags.
    flags: u32,
}

const PLANE_FACTOR: u32 = 0xffffu;
const PLANE_VALID: u32 = 0x10000u;
const PLANE_MOVED: u32 = 0x20000u;
const PLANE_UNCERTAIN: u32 = 0x40000u;

// An append list: the count, then the items (GPU-side only: the host reads it as words).
struct List {
    count: atomic<u32>,
    items: array<u32>,
}
