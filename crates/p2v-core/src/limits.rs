//! Memory estimates of the pipelines, checked before the work starts: a resolution or a mesh
//! too big for the machine is refused with the estimate ([`ErrorKind::ResourceLimit`]) instead
//! of failing in an allocation halfway, or being killed by the operating system.
//!
//! Everything the pipelines allocate grows with the number of active voxels and of
//! (voxel, triangle) pairs of each level, and with the triangle count. A plane crosses about
//! `(|n_x| + |n_y| + |n_z|) r²` voxels per unit of area (at most `√3 r²`), and closed voxels
//! that a triangle only touches add a little, so the voxels of a level are bounded by
//! `VOXELS_PER_AREA · A · r²` for a mesh of area `A` in the normalized frame, plus one per
//! triangle for meshes whose triangles are smaller than a voxel. The constants come from the
//! shared meshes (active-voxel counts at 256–1024 and the peak resident memory of `p2v`, see
//! each constant); the estimates came out 1.2–2× above the measured peaks, never below.
//!
//! The limit ([`MemoryLimit`]) is by default the memory the system reports available
//! (`MemAvailable` of `/proc/meminfo` on Linux; no limit where it cannot be read).

use crate::error::{Error, ErrorKind, Result};

/// Active voxels per unit of normalized area and `r²`. Measured on the shared meshes at 256,
/// 512 and 1024: 0.95–1.5, and 2.04 for woody.obj, a flat mesh on a grid plane, which
/// activates the voxels on both sides (the worst case of the closed-voxel rule).
pub(crate) const VOXELS_PER_AREA: f64 = 2.1;
/// (voxel, triangle) pairs per active voxel, beyond [`PAIRS_PER_TRIANGLE`]: measured at most
/// 2.42 per voxel (cycloidal.ply at 256, parts close together) of which the bound on the voxels
/// already covers all but 1.6.
pub(crate) const PAIRS_PER_VOXEL: f64 = 1.6;
/// (voxel, triangle) pairs per triangle, for triangles smaller than a voxel (igea.ply at 256:
/// 3.6 per triangle).
pub(crate) const PAIRS_PER_TRIANGLE: f64 = 4.0;
/// Peak bytes per active voxel while encoding one level (keys, pivots, signs, token bytes).
/// Measured 73 per voxel for spot.obj at 1024 (198 MB in all), against the bound on the voxels.
pub(crate) const ENCODE_BYTES_PER_VOXEL: f64 = 60.0;
/// Peak bytes per (voxel, triangle) pair while finding the active voxels (the pair list and
/// its per-thread chunks, the triangle lists).
pub(crate) const ENCODE_BYTES_PER_PAIR: f64 = 20.0;
/// Bytes per triangle of the encoder's per-mesh structures: the normalized copy, pseudonormals
/// (84), closest-point BVH (84 + nodes), winding-number tree (72 + nodes), their builds and the
/// readers' temporaries.
pub(crate) const MESH_BYTES_PER_TRIANGLE: f64 = 420.0;
/// Peak bytes per decode cell: lifted planes, field with its corner table and crack-closing
/// growth, marching cubes buffers and the output mesh with its input-frame copy. Measured 190
/// (spot.obj, pivot-512 decoded at 1024), 222 (spot.obj at 1024) and 255 (igea.ply at 512).
pub(crate) const DECODE_BYTES_PER_CELL: f64 = 300.0;
/// Peak bytes per active voxel of a watertight conversion: its active voxels, the distance
/// probe, the field on the cells around the near vertices (about two per active voxel) and
/// marching cubes with the output mesh. Measured 380 (spot.obj at 1024) and 400 (igea.ply at
/// 512) per active voxel, against the bound on the voxels.
pub const WATERTIGHT_BYTES_PER_VOXEL: f64 = 400.0;

/// How much memory a pipeline may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MemoryLimit {
    /// What the system reports available when the check runs ([`available_memory`]).
    #[default]
    Available,
    /// At most this many bytes.
    Bytes(u64),
    /// No check.
    Unlimited,
}

impl MemoryLimit {
    /// The limit in bytes, if any.
    pub fn bytes(&self) -> Option<u64> {
        match self {
            MemoryLimit::Available => available_memory(),
            MemoryLimit::Bytes(b) => Some(*b),
            MemoryLimit::Unlimited => None,
        }
    }

    /// This limit shared by `n` concurrent jobs: `1/n` of it each.
    pub fn share(&self, n: usize) -> MemoryLimit {
        match self.bytes() {
            Some(b) => MemoryLimit::Bytes(b / n.max(1) as u64),
            None => MemoryLimit::Unlimited,
        }
    }

    /// Fails with [`ErrorKind::ResourceLimit`] when `needed` bytes (an estimate of `what`) are
    /// over the limit.
    pub fn check(&self, needed: f64, what: &str) -> Result<()> {
        match self.bytes() {
            Some(limit) if needed > limit as f64 => Err(Error::new(
                ErrorKind::ResourceLimit,
                format!(
                    "{what} would need about {} of memory, more than the {} allowed{}",
                    human_bytes(needed),
                    human_bytes(limit as f64),
                    if *self == MemoryLimit::Available {
                        " (the memory available now): use a lower resolution"
                    } else {
                        ": use a lower resolution or raise the limit"
                    }
                ),
            )),
            _ => Ok(()),
        }
    }
}

/// The memory the system reports available (`MemAvailable` of `/proc/meminfo`), in bytes;
/// `None` where it cannot be read.
pub fn available_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Upper bound on the active voxels of a mesh of `triangles` triangles and area `unit_area`
/// (normalized frame) on a grid of resolution `res`.
pub(crate) fn active_voxels_bound(unit_area: f64, triangles: usize, res: u32) -> f64 {
    let r = f64::from(res);
    VOXELS_PER_AREA * unit_area * r * r + triangles as f64
}

/// Estimated peak bytes of encoding a mesh of `triangles` triangles and area `unit_area`
/// (normalized frame) at the token `levels`. Levels are encoded one after the other, but
/// their pivots are kept until the tokens are written, so the finest level's work adds to the
/// coarser levels' results.
pub fn encode_bytes(unit_area: f64, triangles: usize, levels: &[u32]) -> f64 {
    let per_level = |r: u32| {
        let voxels = active_voxels_bound(unit_area, triangles, r);
        let pairs = PAIRS_PER_VOXEL * voxels + PAIRS_PER_TRIANGLE * triangles as f64;
        (voxels, ENCODE_BYTES_PER_VOXEL * voxels + ENCODE_BYTES_PER_PAIR * pairs)
    };
    // Results kept per voxel of the finished levels: pivot, sign, level (and their file bytes).
    const KEPT_BYTES_PER_VOXEL: f64 = 28.0;
    let (mut kept, mut peak) = (0.0f64, 0.0f64);
    for &r in levels {
        let (voxels, work) = per_level(r);
        peak = peak.max(kept + work);
        kept += KEPT_BYTES_PER_VOXEL * voxels;
    }
    MESH_BYTES_PER_TRIANGLE * triangles as f64 + peak.max(kept)
}

/// Peak bytes per crossing cell of the crossing decode ([`crate::decode::crossing`]): the cell with its
/// corner values, its field, marching cubes and the output mesh. Measured about 210 (igea.ply,
/// pyramid-512 and pyramid-1024, where the crossing cells were `m²` per token of factor `m`).
pub(crate) const CROSSING_BYTES_PER_CELL: f64 = 250.0;

/// Crossing cells per token of factor `m`, in units of `m²`: a plane across a voxel of `m³`
/// cells crosses up to `√3 m²` of them (measured 1.0 on average on igea.ply).
pub(crate) const CROSSING_CELLS_PER_M2: f64 = 1.8;

/// Bytes per covered cell of the crossing decode: the plane value at its centre and its share
/// of the token slots.
pub(crate) const COVERED_BYTES_PER_CELL: f64 = 8.0;

/// Estimated peak bytes of decoding `tokens_per_level` tokens of the grid `levels` on a grid of
/// resolution `res` (each token of level `r` covers `m³` cells, `m = res / r`): every covered
/// cell lifted, or with `crossing` the crossing decode ([`crate::decode::crossing::serves`]), which
/// makes only the about `m²` cells per token that the surface crosses.
pub fn decode_bytes(tokens_per_level: &[usize], levels: &[u32], res: u32, crossing: bool) -> f64 {
    let per_cell = |m: f64| {
        if crossing {
            CROSSING_BYTES_PER_CELL * CROSSING_CELLS_PER_M2 * m * m
                + COVERED_BYTES_PER_CELL * m.powi(3)
        } else {
            DECODE_BYTES_PER_CELL * m.powi(3)
        }
    };
    let bytes: f64 = tokens_per_level
        .iter()
        .zip(levels)
        .map(|(&n, &r)| n as f64 * per_cell(f64::from(res) / f64::from(r.max(1))))
        .sum();
    let r1 = f64::from(res) + 1.0;
    // Three row indices over the vertex grid (cells, vertices, crack closing), 4 bytes a row.
    bytes + 12.0 * r1 * r1
}

/// Estimated peak bytes of converting a mesh of `triangles` triangles and area `unit_area`
/// (normalized frame) into a watertight one at resolution `res` with an offset of `offset`
/// voxels. The band, the near vertices and the meshed cells all grow about linearly with the
/// offset beyond the 0.75 voxels [`WATERTIGHT_BYTES_PER_VOXEL`] was measured at.
pub fn watertight_bytes(unit_area: f64, triangles: usize, res: u32, offset: f64) -> f64 {
    let voxels = active_voxels_bound(unit_area, triangles, res);
    let pairs = PAIRS_PER_VOXEL * voxels + PAIRS_PER_TRIANGLE * triangles as f64;
    MESH_BYTES_PER_TRIANGLE * triangles as f64
        + WATERTIGHT_BYTES_PER_VOXEL * voxels * (offset / 0.75).max(1.0)
        + ENCODE_BYTES_PER_PAIR * pairs
}

/// `bytes` for people: `512 MiB`, `3.2 GiB`.
pub fn human_bytes(bytes: f64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut x = bytes.max(0.0);
    let mut unit = 0;
    while x >= 1024.0 && unit + 1 < UNITS.len() {
        x /= 1024.0;
        unit += 1;
    }
    if unit == 0 { format!("{x:.0} B") } else { format!("{x:.1} {}", UNITS[unit]) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_refuse_with_the_estimate_and_share_between_jobs() {
        let limit = MemoryLimit::Bytes(1 << 30);
        assert!(limit.check(1e9, "a small job").is_ok());
        let e = limit
            .check(3.5 * (1u64 << 30) as f64, "encoding x.obj at pivot-2048")
            .expect_err("over the limit");
        assert_eq!(e.kind(), ErrorKind::ResourceLimit);
        let msg = e.to_string();
        assert!(
            msg.contains("3.5 GiB") && msg.contains("1.0 GiB") && msg.contains("x.obj"),
            "{msg}"
        );
        assert_eq!(limit.share(4), MemoryLimit::Bytes(1 << 28));
        assert!(MemoryLimit::Unlimited.check(f64::MAX, "anything").is_ok());
        assert_eq!(MemoryLimit::Unlimited.share(2), MemoryLimit::Unlimited);
    }

    #[test]
    fn estimates_grow_with_resolution_and_area() {
        let e = |area, res| encode_bytes(area, 1000, &[res]);
        assert!(e(1.0, 1024) > 3.5 * e(1.0, 512));
        assert!(e(4.0, 512) > 3.5 * e(1.0, 512));
        // Two levels need more than the finer alone, less than twice.
        let two = encode_bytes(1.0, 1000, &[256, 512]);
        assert!(two > e(1.0, 512) && two < 2.0 * e(1.0, 512));
        // Enough tokens that the cells, not the per-row tables, dominate.
        let d = |res, crossing| decode_bytes(&[1_000_000], &[256], res, crossing);
        assert!(d(512, false) > 7.9 * d(256, false));
        // The crossing decode makes about m² cells per token, not m³.
        assert!(d(1024, true) > 3.5 * d(512, true) && d(1024, true) < 0.5 * d(1024, false));
        assert!(available_memory().is_none_or(|b| b > 0));
        assert_eq!(human_bytes(512.0), "512 B");
        assert_eq!(human_bytes(1.5 * 1024.0 * 1024.0), "1.5 MiB");
    }
}
