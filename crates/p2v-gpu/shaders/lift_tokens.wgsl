// Lifting, per token: a token (pivot, sign, level) -> the plane of its voxel, as
// p2v-core's `lift::lift_token` (the CPU twin) computes it: the voxel of the pivot on its
// level's grid, the unit normal s (c - p)/|c - p| and value s |c - p| at the voxel centre c,
// and whether the encoder had moved the pivot (on the wall of the voxel shrunk by wall_eps·h,
// or center_eps·h from its centre).
//
// Precision: the CPU works in f64. Here the voxel centres and walls come from a host table in
// two f32 words each (hi + lo), so the offsets c - p and p - wall are exact to about one f32
// ulp of h however far the voxel lies from the origin. Every decision that depends on a
// threshold (the voxel containing p, on a wall or not, off the centre or not, a degenerate
// token) is flagged UNCERTAIN when the offset lies within token_margin·h of the threshold; the
// host recomputes those tokens with the CPU twin and overwrites their records, so the
// decisions always equal the CPU's. Normals and values carry f32 rounding only.
//
// Prepended: shared/structs.wgsl, shared/grid.wgsl.

@group(0) @binding(1) var<storage, read> levels: array<Level>;
// Per level and voxel index i in 0..=res: (centre_i hi, centre_i lo, wall_i hi, wall_i lo),
// normalized frame; wall i is the plane -0.5 + i h.
@group(0) @binding(2) var<storage, read> level_table: array<vec4<f32>>;
// Window: tokens base..base + count.
@group(0) @binding(3) var<storage, read> tokens: array<Token>;
@group(0) @binding(4) var<storage, read_write> planes: array<TokenPlane>;
// Global indices of the uncertain tokens.
@group(0) @binding(5) var<storage, read_write> uncertain: List;
// Covered decode cells per decode x-plane (for the host's slab plan).
@group(0) @binding(6) var<storage, read_write> plane_cells: array<atomic<u32>>;

@compute @workgroup_size(64)
fn lift_tokens(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) groups: vec3<u32>) {
    let t = item_of(gid, groups, WG);
    if t >= params.count {
        return;
    }
    let token = tokens[t];
    let level = levels[(token.code >> 8u) & 0xffu];
    let r = level.res;
    let margin = params.token_margin * level.h;
    let wall = params.wall_eps * level.h;
    let wall_tol = 0.25 * wall;
    var cell = vec3<u32>(0u);
    var u = vec3<f32>(0.0);
    var uncertain_token = false;
    var on_wall = false;
    for (var a = 0u; a < 3u; a++) {
        let p = token.pivot[a];
        let i = u32(clamp(floor((p + 0.5) * f32(r)), 0.0, f32(r - 1u)));
        let lower = level_table[level.table + i];
        let upper = level_table[level.table + i + 1u];
        let below = (p - lower.z) - lower.w;
        let above = (upper.z - p) + upper.w;
        // The CPU clamps into the grid, so only walls inside the grid are decisions.
        if (below < margin && i > 0u) || (above < margin && i + 1u < r) {
            uncertain_token = true;
        }
        let d_lower = abs(below - wall);
        let d_upper = abs(above - wall);
        on_wall = on_wall || d_lower <= wall_tol || d_upper <= wall_tol;
        if abs(d_lower - wall_tol) < margin || abs(d_upper - wall_tol) < margin {
            uncertain_token = true;
        }
        cell[a] = i;
        u[a] = (lower.x - p) + lower.y;
    }
    let dist = length(u);
    // The CPU drops tokens closer than 1e-9 h to their centre: the host decides those.
    if dist < margin {
        uncertain_token = true;
    }
    let center = params.center_eps * level.h;
    let off_center = abs(dist - center) <= 0.05 * center;
    if abs(abs(dist - center) - 0.05 * center) < margin {
        uncertain_token = true;
    }
    let s = select(1.0, -1.0, (token.code & 1u) != 0u);
    var flags = level.factor | PLANE_VALID;
    if on_wall || off_center {
        flags |= PLANE_MOVED;
    }
    if uncertain_token {
        flags |= PLANE_UNCERTAIN;
        let slot = atomicAdd(&uncertain.count, 1u);
        if slot < params.capacity {
            uncertain.items[slot] = params.base + t;
        }
    }
    var n = vec3<f32>(0.0);
    if dist > 0.0 {
        n = s * (u / dist);
    }
    planes[t] = TokenPlane(n, s * dist, cell, flags);
}

// Adds every valid token's decode cells to the count of their decode x-plane.
@compute @workgroup_size(64)
fn count_planes(@builtin(global_invocation_id) gid: vec3<u32>,
                @builtin(num_workgroups) groups: vec3<u32>) {
    let t = item_of(gid, groups, WG);
    if t >= params.count {
        return;
    }
    let plane = planes[t];
    if (plane.flags & PLANE_VALID) == 0u {
        return;
    }
    let m = plane.flags & PLANE_FACTOR;
    for (var a = 0u; a < m; a++) {
        atomicAdd(&plane_cells[plane.cell.x * m + a], m * m);
    }
}
