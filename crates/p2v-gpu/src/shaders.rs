//! The WGSL stages of `shaders/` (this crate's folder, shown at the repository root as a link),
//! how each is put together from the shared files it needs, and the structs that cross to them.
//!
//! WGSL has no includes: a stage's source is its shared files (`shaders/shared/*.wgsl`, in the
//! order [`Stage::shared`] gives) followed by the stage file. `shared/structs.wgsl` holds every
//! struct the host and the stages share; each one the host reads or writes has a `#[repr(C)]`
//! mirror here, and a test compares the two member by member through naga's reflection. Every
//! stage file has a CPU twin of the same name in `p2v-core` ([`p2v_core::twins`]).

use bytemuck::{Pod, Zeroable};

/// The shared files: name and source.
pub const SHARED: [(&str, &str); 4] = [
    ("shared/structs.wgsl", include_str!("../shaders/shared/structs.wgsl")),
    ("shared/grid.wgsl", include_str!("../shaders/shared/grid.wgsl")),
    ("shared/cells.wgsl", include_str!("../shaders/shared/cells.wgsl")),
    ("shared/vertices.wgsl", include_str!("../shaders/shared/vertices.wgsl")),
];

/// The compute stages of the GPU decoder, one WGSL file each, in pipeline order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stage {
    /// `lift_tokens.wgsl`: per token, its voxel, plane and moved flag.
    LiftTokens,
    /// `lift_cells.wgsl`: the decode cells of the planes, sorted by rows.
    LiftCells,
    /// `average_field.wgsl`: the vertices of the cells and their averaged values.
    AverageField,
    /// `crack_candidates.wgsl`: the cells across sign-changing faces.
    CrackCandidates,
    /// `mc_classify.wgsl`: case and triangle count per cell.
    McClassify,
    /// `mc_emit.wgsl`: triangles as grid-edge ids.
    McEmit,
    /// `mc_vertices.wgsl`: one vertex per used edge, triangles re-indexed.
    McVertices,
    /// `exclusive_scan.wgsl`: exclusive prefix sums between the stages.
    ExclusiveScan,
}

impl Stage {
    /// Every stage.
    pub const ALL: [Stage; 8] = [
        Stage::LiftTokens,
        Stage::LiftCells,
        Stage::AverageField,
        Stage::CrackCandidates,
        Stage::McClassify,
        Stage::McEmit,
        Stage::McVertices,
        Stage::ExclusiveScan,
    ];

    /// The stage's file in `shaders/`.
    pub fn file(self) -> &'static str {
        match self {
            Stage::LiftTokens => "lift_tokens.wgsl",
            Stage::LiftCells => "lift_cells.wgsl",
            Stage::AverageField => "average_field.wgsl",
            Stage::CrackCandidates => "crack_candidates.wgsl",
            Stage::McClassify => "mc_classify.wgsl",
            Stage::McEmit => "mc_emit.wgsl",
            Stage::McVertices => "mc_vertices.wgsl",
            Stage::ExclusiveScan => "exclusive_scan.wgsl",
        }
    }

    /// The shared files the stage needs, in order.
    pub fn shared(self) -> &'static [&'static str] {
        const BASE: &[&str] = &["shared/structs.wgsl", "shared/grid.wgsl"];
        match self {
            Stage::LiftTokens | Stage::LiftCells | Stage::ExclusiveScan => BASE,
            Stage::AverageField => {
                &["shared/structs.wgsl", "shared/grid.wgsl", "shared/cells.wgsl"]
            }
            Stage::CrackCandidates => &[
                "shared/structs.wgsl",
                "shared/grid.wgsl",
                "shared/cells.wgsl",
                "shared/vertices.wgsl",
            ],
            Stage::McClassify | Stage::McEmit | Stage::McVertices => {
                &["shared/structs.wgsl", "shared/grid.wgsl", "shared/vertices.wgsl"]
            }
        }
    }

    /// The stage file's own source.
    pub fn body(self) -> &'static str {
        match self {
            Stage::LiftTokens => include_str!("../shaders/lift_tokens.wgsl"),
            Stage::LiftCells => include_str!("../shaders/lift_cells.wgsl"),
            Stage::AverageField => include_str!("../shaders/average_field.wgsl"),
            Stage::CrackCandidates => include_str!("../shaders/crack_candidates.wgsl"),
            Stage::McClassify => include_str!("../shaders/mc_classify.wgsl"),
            Stage::McEmit => include_str!("../shaders/mc_emit.wgsl"),
            Stage::McVertices => include_str!("../shaders/mc_vertices.wgsl"),
            Stage::ExclusiveScan => include_str!("../shaders/exclusive_scan.wgsl"),
        }
    }

    /// The full source of the stage: its shared files, then its own.
    pub fn source(self) -> String {
        let mut source = String::new();
        for file in self.shared() {
            if let Some((_, text)) = SHARED.iter().find(|s| s.0 == *file) {
                source.push_str(text);
                source.push('\n');
            }
        }
        source.push_str(self.body());
        source
    }
}

/// Dispatch parameters of every stage: `Params` of `shaders/shared/structs.wgsl` (field
/// meanings there).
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

/// One token level: `Level` of `shaders/shared/structs.wgsl`.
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

/// One token: `Token` of `shaders/shared/structs.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, Pod, Zeroable)]
pub struct GpuToken {
    /// Pivot, normalized frame.
    pub pivot: [f32; 3],
    /// Bit 0: negative sign; bits 8..16: level index.
    pub code: u32,
}

/// The plane of one token: `TokenPlane` of `shaders/shared/structs.wgsl`.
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
/// Items per block of the scan (`BLOCK` in `shaders/exclusive_scan.wgsl`).
pub const SCAN_BLOCK: u32 = 1024;

#[cfg(test)]
mod tests {
    use super::*;

    /// Every file in `shaders/` parses and validates, as composed for its stage; every file is
    /// a stage or a shared file, and every stage and shared file is on disk as compiled in.
    #[test]
    fn every_shader_parses_and_validates() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
        let known: Vec<(&str, &str)> =
            Stage::ALL.iter().map(|s| (s.file(), s.body())).chain(SHARED).collect();
        let mut on_disk = Vec::new();
        for sub in ["", "shared"] {
            for entry in std::fs::read_dir(dir.join(sub)).expect("shaders dir") {
                let path = entry.expect("entry").path();
                if path.extension().is_some_and(|e| e == "wgsl") {
                    let name = path.file_name().expect("name").to_string_lossy().into_owned();
                    let name = if sub.is_empty() { name } else { format!("{sub}/{name}") };
                    let text = std::fs::read_to_string(&path).expect("read shader");
                    let (_, compiled) = known
                        .iter()
                        .find(|s| s.0 == name)
                        .unwrap_or_else(|| panic!("{name} is neither a Stage nor in SHARED"));
                    assert_eq!(&text, compiled, "{name}: stale include");
                    on_disk.push(name);
                }
            }
        }
        assert_eq!(on_disk.len(), known.len(), "{on_disk:?}");
        for stage in Stage::ALL {
            let source = stage.source();
            let name = stage.file();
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

    /// A struct's size and its members' names and offsets, in declaration order.
    type Layout = (usize, Vec<(String, usize)>);

    /// A Rust mirror's [`Layout`].
    macro_rules! layout {
        ($t:ty { $($field:ident),* $(,)? }) => {
            (
                std::mem::size_of::<$t>(),
                vec![$((stringify!($field).to_string(), std::mem::offset_of!($t, $field))),*],
            )
        };
    }

    /// Every struct of `shared/structs.wgsl` has a `#[repr(C)]` mirror of the same size with
    /// the same members at the same offsets, or is one the host never reads or writes as a
    /// struct; naga computes the WGSL layouts.
    #[test]
    fn every_shared_struct_matches_its_rust_mirror() {
        let mirrors: Vec<(&str, Layout)> = vec![
            (
                "Params",
                layout!(Params {
                    res,
                    cell_x0,
                    cell_x1,
                    own_x0,
                    own_x1,
                    vertex_x0,
                    vertex_x1,
                    count,
                    base,
                    capacity,
                    flags,
                    host_count,
                    h,
                    snap,
                    value_margin,
                    token_margin,
                    wall_eps,
                    center_eps,
                    pad0,
                    pad1,
                }),
            ),
            ("Level", layout!(GpuLevel { res, factor, h, table })),
            ("Token", layout!(GpuToken { pivot, code })),
            ("TokenPlane", layout!(GpuTokenPlane { normal, center_value, cell, flags })),
        ];
        // An append list: a count and a runtime-sized array, read back as plain words.
        let gpu_only = ["List"];
        let source = SHARED[0].1;
        let module = naga::front::wgsl::parse_str(source).expect("structs.wgsl parses");
        let mut seen = Vec::new();
        for (_, ty) in module.types.iter() {
            let (Some(name), naga::TypeInner::Struct { members, span }) = (&ty.name, &ty.inner)
            else {
                continue;
            };
            seen.push(name.clone());
            if gpu_only.contains(&name.as_str()) {
                continue;
            }
            let (_, (size, fields)) = mirrors
                .iter()
                .find(|m| m.0 == name)
                .unwrap_or_else(|| panic!("struct {name} has no Rust mirror"));
            let wgsl: Vec<(String, usize)> = members
                .iter()
                .map(|m| (m.name.clone().unwrap_or_default(), m.offset as usize))
                .collect();
            assert_eq!(*span as usize, *size, "{name}: size");
            assert_eq!(&wgsl, fields, "{name}: members");
        }
        for (name, _) in &mirrors {
            assert!(seen.iter().any(|s| s == name), "mirror {name} has no WGSL struct");
        }
    }
}
