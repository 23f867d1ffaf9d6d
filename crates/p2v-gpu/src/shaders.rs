//! The WGSL stages of `shaders/` (repository root), how each is put together from the shared
//! files it needs, and the structs that cross to them.
//!
//! WGSL has no includes: a stage's source is its shared files (`shaders/shared/*.wgsl`, in the
//! order of [`STAGES`]) followed by the stage file. Every stage file has a CPU twin of the same
//! name in `p2v-core` (see `ARCHITECTURE.md`).

use bytemuck::{Pod, Zeroable};

/// The shared files: name and source.
pub const SHARED: [(&str, &str); 3] = [
    ("shared/grid.wgsl", include_str!("../../../shaders/shared/grid.wgsl")),
    ("shared/cells.wgsl", include_str!("../../../shaders/shared/cells.wgsl")),
    ("shared/vertices.wgsl", include_str!("../../../shaders/shared/vertices.wgsl")),
];

/// Every stage file: name, the shared files it needs (in order), source.
pub const STAGES: [(&str, &[&str], &str); 8] = [
    ("lift_tokens.wgsl", &["shared/grid.wgsl"], include_str!("../../../shaders/lift_tokens.wgsl")),
    ("lift_cells.wgsl", &["shared/grid.wgsl"], include_str!("../../../shaders/lift_cells.wgsl")),
    (
        "average_field.wgsl",
        &["shared/grid.wgsl", "shared/cells.wgsl"],
        include_str!("../../../shaders/average_field.wgsl"),
    ),
    (
        "crack_candidates.wgsl",
        &["shared/grid.wgsl", "shared/cells.wgsl", "shared/vertices.wgsl"],
        include_str!("../../../shaders/crack_candidates.wgsl"),
    ),
    (
        "mc_classify.wgsl",
        &["shared/grid.wgsl", "shared/vertices.wgsl"],
        include_str!("../../../shaders/mc_classify.wgsl"),
    ),
    (
        "mc_emit.wgsl",
        &["shared/grid.wgsl", "shared/vertices.wgsl"],
        include_str!("../../../shaders/mc_emit.wgsl"),
    ),
    (
        "mc_vertices.wgsl",
        &["shared/grid.wgsl", "shared/vertices.wgsl"],
        include_str!("../../../shaders/mc_vertices.wgsl"),
    ),
    ("scan.wgsl", &["shared/grid.wgsl"], include_str!("../../../shaders/scan.wgsl")),
];

/// The full source of stage `name` (shared files first), or `None` for an unknown name.
pub fn stage_source(name: &str) -> Option<String> {
    let (_, shared, body) = STAGES.iter().find(|s| s.0 == name)?;
    let mut source = String::new();
    for file in *shared {
        let (_, text) = SHARED.iter().find(|s| s.0 == *file)?;
        source.push_str(text);
        source.push('\n');
    }
    source.push_str(body);
    Some(source)
}

/// Dispatch parameters of every stage. Keep in sync with `Params` in
/// `shaders/shared/grid.wgsl` (field meanings there).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, Pod, Zeroable)]
pub struct Params {
    /// Decode grid resolution.
    pub res: u32,
    /// First cell plane the slab holds.
    pub cell_x0: u32,
    /// One past the last cell plane the slab holds.
    pub cell_x1: u32,
    /// First cell plane the slab owns.
    pub own_x0: u32,
    /// One past the last cell plane the slab owns.
    pub own_x1: u32,
    /// First vertex plane of the slab.
    pub vertex_x0: u32,
    /// One past the last vertex plane of the slab.
    pub vertex_x1: u32,
    /// Items of the dispatch.
    pub count: u32,
    /// Index of the first item in the bound window.
    pub base: u32,
    /// Capacity of the bound append list.
    pub capacity: u32,
    /// Bit 0: plain averaging.
    pub flags: u32,
    /// Entries of the host table of exact vertex values.
    pub host_count: u32,
    /// Decode cell size, normalized units.
    pub h: f32,
    /// `ZERO_SNAP · h`.
    pub snap: f32,
    /// Margin of vertex values around the snap threshold, normalized units.
    pub value_margin: f32,
    /// Margin of per-token decisions, fraction of the level's `h`.
    pub token_margin: f32,
    /// The encoder's `wall_eps`.
    pub wall_eps: f32,
    /// The encoder's `center_eps`.
    pub center_eps: f32,
    /// Padding to a multiple of 16 bytes.
    pub pad0: u32,
    /// Padding to a multiple of 16 bytes.
    pub pad1: u32,
}

/// One token level. Keep in sync with `Level` in `shaders/lift_tokens.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, Pod, Zeroable)]
pub struct GpuLevel {
    /// The level's resolution.
    pub res: u32,
    /// Decode cells per voxel edge.
    pub factor: u32,
    /// The level's voxel size, normalized units.
    pub h: f32,
    /// First entry of the level in the level table.
    pub table: u32,
}

/// One token. Keep in sync with `Token` in `shaders/lift_tokens.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, Pod, Zeroable)]
pub struct GpuToken {
    /// Pivot, normalized frame.
    pub pivot: [f32; 3],
    /// Bit 0: negative sign; bits 8..16: level index.
    pub code: u32,
}

/// The plane of one token. Keep in sync with `TokenPlane` in `shaders/lift_tokens.wgsl` and
/// `shaders/lift_cells.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Pod, Zeroable)]
pub struct GpuTokenPlane {
    /// Unit normal.
    pub normal: [f32; 3],
    /// Plane value at the voxel centre.
    pub center_value: f32,
    /// The voxel on the token's level.
    pub cell: [u32; 3],
    /// Bits 0..16: factor; `PLANE_*` flags.
    pub flags: u32,
}

/// Bits of [`GpuTokenPlane::flags`] holding the factor.
pub const PLANE_FACTOR: u32 = 0xffff;
/// [`GpuTokenPlane::flags`]: the token has a plane.
pub const PLANE_VALID: u32 = 0x1_0000;
/// [`GpuTokenPlane::flags`]: the encoder had moved the pivot.
pub const PLANE_MOVED: u32 = 0x2_0000;
/// [`GpuTokenPlane::flags`]: a decision was too close to call in `f32`.
pub const PLANE_UNCERTAIN: u32 = 0x4_0000;

/// Cell info word (`shaders/shared/grid.wgsl`): the token index.
pub const INFO_TOKEN: u32 = 0x3fff_ffff;
/// Cell info word: the token's pivot had been moved.
pub const INFO_MOVED: u32 = 0x4000_0000;
/// Cell info word: the cell has a token (not added by crack closing).
pub const INFO_COVERED: u32 = 0x8000_0000;
/// Words per uncertain-vertex record of `shaders/average_field.wgsl`.
pub const UNCERTAIN_WORDS: usize = 11;
/// Invocations per workgroup of every stage but the scan (`WG` in the shaders).
pub const WORKGROUP: u32 = 64;
/// Items per block of the scan (`BLOCK` in `shaders/scan.wgsl`).
pub const SCAN_BLOCK: u32 = 1024;

#[cfg(test)]
mod tests {
    use super::*;

    /// Every file in `shaders/` parses and validates, as composed for its stage; every file is
    /// in the tables above and every table entry is a file.
    #[test]
    fn every_shader_parses_and_validates() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shaders");
        let mut on_disk = Vec::new();
        for sub in ["", "shared"] {
            for entry in std::fs::read_dir(dir.join(sub)).expect("shaders dir") {
                let path = entry.expect("entry").path();
                if path.extension().is_some_and(|e| e == "wgsl") {
                    let name = path.file_name().expect("name").to_string_lossy().into_owned();
                    on_disk.push(if sub.is_empty() { name } else { format!("{sub}/{name}") });
                    let text = std::fs::read_to_string(&path).expect("read shader");
                    let known = STAGES.iter().map(|s| (s.0, s.2)).chain(SHARED);
                    let name = on_disk.last().expect("pushed");
                    let (_, compiled) = known
                        .into_iter()
                        .find(|s| s.0 == name)
                        .unwrap_or_else(|| panic!("{name} is not in STAGES or SHARED"));
                    assert_eq!(text, compiled, "{name}: stale include");
                }
            }
        }
        assert_eq!(on_disk.len(), STAGES.len() + SHARED.len(), "{on_disk:?}");
        for (name, _, _) in STAGES {
            let source = stage_source(name).expect("source");
            let module = naga::front::wgsl::parse_str(&source)
                .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(&source)));
            naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                naga::valid::Capabilities::empty(),
            )
            .validate(&module)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(&source)));
        }
    }

    /// Size and member offsets of the WGSL struct `name` of `stage`.
    fn wgsl_layout(stage: &str, name: &str) -> (u32, Vec<(String, u32)>) {
        let source = stage_source(stage).expect("source");
        let module = naga::front::wgsl::parse_str(&source).expect("parse");
        let ty = module
            .types
            .iter()
            .find(|(_, t)| t.name.as_deref() == Some(name))
            .unwrap_or_else(|| panic!("no struct {name} in {stage}"))
            .1;
        match &ty.inner {
            naga::TypeInner::Struct { members, span } => (
                *span,
                members.iter().map(|m| (m.name.clone().unwrap_or_default(), m.offset)).collect(),
            ),
            other => panic!("{name} is {other:?}"),
        }
    }

    #[test]
    fn pod_mirrors_match_the_wgsl_layouts() {
        use std::mem::{offset_of, size_of};
        let (span, members) = wgsl_layout("lift_tokens.wgsl", "Params");
        assert_eq!(span as usize, size_of::<Params>());
        let offsets = [
            ("res", offset_of!(Params, res)),
            ("cell_x0", offset_of!(Params, cell_x0)),
            ("cell_x1", offset_of!(Params, cell_x1)),
            ("own_x0", offset_of!(Params, own_x0)),
            ("own_x1", offset_of!(Params, own_x1)),
            ("vertex_x0", offset_of!(Params, vertex_x0)),
            ("vertex_x1", offset_of!(Params, vertex_x1)),
            ("count", offset_of!(Params, count)),
            ("base", offset_of!(Params, base)),
            ("capacity", offset_of!(Params, capacity)),
            ("flags", offset_of!(Params, flags)),
            ("host_count", offset_of!(Params, host_count)),
            ("h", offset_of!(Params, h)),
            ("snap", offset_of!(Params, snap)),
            ("value_margin", offset_of!(Params, value_margin)),
            ("token_margin", offset_of!(Params, token_margin)),
            ("wall_eps", offset_of!(Params, wall_eps)),
            ("center_eps", offset_of!(Params, center_eps)),
            ("pad0", offset_of!(Params, pad0)),
            ("pad1", offset_of!(Params, pad1)),
        ];
        let rust: Vec<(String, u32)> =
            offsets.iter().map(|(n, o)| ((*n).to_string(), *o as u32)).collect();
        assert_eq!(members, rust);

        let (span, members) = wgsl_layout("lift_tokens.wgsl", "Level");
        assert_eq!(span as usize, size_of::<GpuLevel>());
        assert_eq!(
            members.iter().map(|m| m.1 as usize).collect::<Vec<_>>(),
            [
                offset_of!(GpuLevel, res),
                offset_of!(GpuLevel, factor),
                offset_of!(GpuLevel, h),
                offset_of!(GpuLevel, table)
            ]
        );

        let (span, members) = wgsl_layout("lift_tokens.wgsl", "Token");
        assert_eq!(span as usize, size_of::<GpuToken>());
        assert_eq!(
            members.iter().map(|m| m.1 as usize).collect::<Vec<_>>(),
            [offset_of!(GpuToken, pivot), offset_of!(GpuToken, code)]
        );

        for stage in ["lift_tokens.wgsl", "lift_cells.wgsl"] {
            let (span, members) = wgsl_layout(stage, "TokenPlane");
            assert_eq!(span as usize, size_of::<GpuTokenPlane>(), "{stage}");
            assert_eq!(
                members.iter().map(|m| m.1 as usize).collect::<Vec<_>>(),
                [
                    offset_of!(GpuTokenPlane, normal),
                    offset_of!(GpuTokenPlane, center_value),
                    offset_of!(GpuTokenPlane, cell),
                    offset_of!(GpuTokenPlane, flags)
                ],
                "{stage}"
            );
        }
    }
}
