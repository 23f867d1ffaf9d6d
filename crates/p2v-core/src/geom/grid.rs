//! The voxel grid of resolution `r` over the normalized cube (SPEC §1), and packed cell keys.
//!
//! Voxel size `h = 1/r`; voxel `(i, j, k)` spans `[-0.5 + i h, -0.5 + (i + 1) h]` per axis;
//! grid vertices are `(i, j, k) ∈ {0..=r}^3`. A cell or vertex index packs into one `u64` key
//! `i << 42 | j << 21 | k`, so that sorting keys sorts cells in `(i, j, k)` order and a key
//! shifted right by 21 identifies its row `(i, j)`. Also the counting sort
//! (`group_by_bucket`) that the passes bucketing by row, slab or vertex share.

use glam::{DVec3, UVec3, Vec3};

use crate::error::{Error, Result};

/// Largest supported resolution. Dense per-row tables are `O(r^2)`; 2048 keeps them at 16 MiB.
pub const MAX_RESOLUTION: u32 = 2048;

/// Bits per axis in a packed key.
pub(crate) const KEY_BITS: u32 = 21;
const KEY_MASK: u64 = (1 << KEY_BITS) - 1;

/// A cubic voxel grid of resolution `res` over `[-0.5, 0.5]^3`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grid {
    res: u32,
}

impl Grid {
    /// A grid of resolution `res`, `2 <= res <= MAX_RESOLUTION`.
    pub fn new(res: u32) -> Result<Self> {
        if !(2..=MAX_RESOLUTION).contains(&res) {
            return Err(Error::options(format!(
                "resolution {res} is out of range: use 2..={MAX_RESOLUTION}"
            )));
        }
        Ok(Grid { res })
    }

    /// Voxels per axis.
    #[inline]
    pub fn res(&self) -> u32 {
        self.res
    }

    /// Voxel edge length `h = 1/r`, normalized units.
    #[inline]
    pub fn h(&self) -> f64 {
        1.0 / f64::from(self.res)
    }

    /// Centre of voxel `idx`, normalized frame.
    #[inline]
    pub fn cell_center(&self, idx: UVec3) -> DVec3 {
        (idx.as_dvec3() + 0.5) * self.h() - 0.5
    }

    /// Minimum corner of voxel `idx` (= grid vertex `idx`), normalized frame.
    #[inline]
    pub fn vertex_pos(&self, idx: UVec3) -> DVec3 {
        idx.as_dvec3() * self.h() - 0.5
    }

    /// The voxel that contains `p` (normalized frame), clamped into the grid.
    #[inline]
    pub fn cell_of(&self, p: Vec3) -> UVec3 {
        let r = f64::from(self.res);
        let q = (p.as_dvec3() + 0.5) * r;
        let c = |x: f64| floor_index(x, self.res - 1);
        UVec3::new(c(q.x), c(q.y), c(q.z))
    }
}

/// `⌊x⌋` clamped into `0..=top`, 0 for NaN. A cast truncates, which is the floor from 0 up:
/// on baseline x86-64 `f64::floor` is a library call, and this runs per point and triangle.
/// The cast also saturates, negatives and NaN to 0, so no `f64::max` is needed for them.
#[inline]
pub(crate) fn floor_index(x: f64, top: u32) -> u32 {
    (x as u32).min(top)
}

/// `⌊x⌋ as i64` (saturating, 0 for NaN) without the library call of `f64::floor`: the cast
/// truncates, one less below zero where that moved `x` up. Exact: a truncated value of more
/// than 53 bits is `x` itself.
#[inline]
pub(crate) fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    t.saturating_sub(i64::from(x < t as f64))
}

/// The largest integer below `x`, `⌈x⌉ − 1`, clamped into `0..=top` ([`floor_index`]'s twin).
#[inline]
pub(crate) fn below_index(x: f64, top: u32) -> u32 {
    let t = x as u32;
    (t - u32::from(t > 0 && f64::from(t) == x)).min(top)
}

/// A counting sort: the values of `items` grouped by their bucket (`< buckets`), in their order
/// within each bucket, and where each bucket starts (`buckets + 1` offsets). `items` is walked
/// twice, to count and to place. The bucketing of triangles by slab, points by grid row and
/// triangles by vertex shares it.
pub(crate) fn group_by_bucket<T: Copy + Default>(
    buckets: usize,
    items: impl Iterator<Item = (usize, T)> + Clone,
) -> (Vec<u32>, Vec<T>) {
    let mut starts = vec![0u32; buckets + 1];
    for (b, _) in items.clone() {
        starts[b + 1] += 1;
    }
    for b in 0..buckets {
        starts[b + 1] += starts[b];
    }
    let mut fill = starts.clone();
    let mut out = vec![T::default(); starts[buckets] as usize];
    for (b, value) in items {
        out[fill[b] as usize] = value;
        fill[b] += 1;
    }
    (starts, out)
}

/// Packs `(i, j, k)` into a key (each below `2^21`).
#[inline]
pub fn pack(idx: UVec3) -> u64 {
    (u64::from(idx.x) << (2 * KEY_BITS)) | (u64::from(idx.y) << KEY_BITS) | u64::from(idx.z)
}

/// Unpacks a key made by [`pack`].
#[inline]
pub fn unpack(key: u64) -> UVec3 {
    UVec3::new(
        (key >> (2 * KEY_BITS)) as u32,
        ((key >> KEY_BITS) & KEY_MASK) as u32,
        (key & KEY_MASK) as u32,
    )
}

/// Constant-time row lookup into a sorted list of packed keys: `rows[i * res + j]` is where
/// row `(i, j)` starts, so finding a cell is a binary search in one short row.
/// Memory: `4 (res² + 1)` bytes.
#[derive(Debug, Clone)]
pub struct CellIndex {
    res: u32,
    rows: Vec<u32>,
}

impl CellIndex {
    /// An index over `keys` (sorted ascending, all `< res` per axis; `res` may be `r + 1` for
    /// grid vertices).
    pub fn new(res: u32, keys: &[u64]) -> CellIndex {
        let nrows = res as usize * res as usize;
        let mut rows = vec![0u32; nrows + 1];
        for &k in keys {
            let idx = unpack(k);
            rows[idx.x as usize * res as usize + idx.y as usize + 1] += 1;
        }
        for r in 0..nrows {
            rows[r + 1] += rows[r];
        }
        CellIndex { res, rows }
    }

    /// The position of `idx` in `keys` (the keys this index was built over).
    #[inline]
    pub fn find(&self, keys: &[u64], idx: UVec3) -> Option<usize> {
        if idx.x >= self.res || idx.y >= self.res || idx.z >= self.res {
            return None;
        }
        let row = idx.x as usize * self.res as usize + idx.y as usize;
        let (a, b) = (self.rows[row] as usize, self.rows[row + 1] as usize);
        let target = pack(idx);
        let slice = &keys[a..b];
        // Rows are short (a surface crosses a grid line a few times), so a scan beats bisection.
        if slice.len() <= 16 {
            slice.iter().position(|&k| k == target).map(|p| a + p)
        } else {
            slice.binary_search(&target).ok().map(|p| a + p)
        }
    }

    /// The keys of row `(i, j)` from cell `(i, j, z)` on, as a range into `keys`: where the
    /// row holds `(i, j, z)`, its position is the range's start, and `(i, j, z + 1)` is next.
    #[inline]
    pub fn row_from(&self, keys: &[u64], i: u32, j: u32, z: u32) -> std::ops::Range<usize> {
        let all = self.row(i, j);
        let first = pack(UVec3::new(i, j, z));
        let slice = &keys[all.clone()];
        let skip = if slice.len() <= 16 {
            slice.iter().position(|&k| k >= first).unwrap_or(slice.len())
        } else {
            slice.partition_point(|&k| k < first)
        };
        all.start + skip..all.end
    }

    /// The keys of row `(i, j)`, as a range into `keys`.
    #[inline]
    pub fn row(&self, i: u32, j: u32) -> std::ops::Range<usize> {
        let row = i as usize * self.res as usize + j as usize;
        self.rows[row] as usize..self.rows[row + 1] as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_and_sort_lexicographically() {
        let a = UVec3::new(3, 2047, 5);
        assert_eq!(unpack(pack(a)), a);
        assert!(pack(UVec3::new(1, 0, 0)) > pack(UVec3::new(0, 2047, 2047)));
        assert!(pack(UVec3::new(0, 1, 0)) > pack(UVec3::new(0, 0, 2047)));
    }

    #[test]
    fn index_bounds_equal_floor_and_ceil_clamped() {
        let top = 7;
        let clamp = |x: f64| if x.is_nan() { 0 } else { x.clamp(0.0, f64::from(top)) as u32 };
        let mut xs = vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -0.0, 1e300, -1e300];
        xs.extend((-40..=120).map(|k| f64::from(k) / 8.0));
        xs.extend((0..=9).flat_map(|k| [f64::from(k).next_down(), f64::from(k).next_up()]));
        xs.extend([2f64.powi(53), 2f64.powi(63), -2f64.powi(63), 1e19, -1e19, -0.5, -1e-300]);
        xs.extend((50..=64).flat_map(|e| {
            let x = 2f64.powi(e);
            [x.next_down(), -x.next_down(), x + 0.5, -x - 0.5, 0.5 - x]
        }));
        for x in xs {
            assert_eq!(floor_index(x, top), clamp(x.floor()), "floor of {x}");
            assert_eq!(below_index(x, top), clamp(x.ceil() - 1.0), "below {x}");
            assert_eq!(floor_i64(x), x.floor() as i64, "floor of {x}");
        }
    }

    #[test]
    fn cell_of_inverts_cell_center() {
        let g = Grid::new(512).expect("grid");
        for idx in [UVec3::ZERO, UVec3::new(17, 300, 511)] {
            assert_eq!(g.cell_of(g.cell_center(idx).as_vec3()), idx);
        }
        assert!(Grid::new(0).is_err());
        assert!(Grid::new(100_000).is_err());
    }

    #[test]
    fn cell_index_finds_every_key_and_nothing_else() {
        let keys: Vec<u64> = [[0, 0, 3], [0, 0, 5], [2, 1, 0], [3, 3, 3]]
            .iter()
            .map(|&[i, j, k]| pack(UVec3::new(i, j, k)))
            .collect();
        let index = CellIndex::new(6, &keys);
        for (n, &k) in keys.iter().enumerate() {
            assert_eq!(index.find(&keys, unpack(k)), Some(n));
        }
        assert_eq!(index.find(&keys, UVec3::new(0, 0, 4)), None);
        assert_eq!(index.find(&keys, UVec3::new(9, 0, 0)), None);
    }

    /// `row_from` starts at the first key of the row at or after the cell, on rows short
    /// enough to scan and on rows long enough to bisect.
    #[test]
    fn a_row_from_a_cell_starts_at_its_first_key_at_or_after_it() {
        let res = 40;
        let mut cells = vec![[0, 0, 3], [0, 0, 5], [2, 1, 0], [3, 3, 39]];
        cells.extend((0..res).filter(|z| z % 3 != 1).map(|z| [1, 1, z]));
        let mut keys: Vec<u64> = cells.iter().map(|&[i, j, k]| pack(UVec3::new(i, j, k))).collect();
        keys.sort_unstable();
        let index = CellIndex::new(res, &keys);
        for (i, j) in [(0, 0), (1, 1), (2, 1), (3, 3), (4, 4)] {
            let row = index.row(i, j);
            for z in 0..res {
                let run = index.row_from(&keys, i, j, z);
                let first = pack(UVec3::new(i, j, z));
                let expected = row.start + keys[row.clone()].iter().filter(|&&k| k < first).count();
                assert_eq!(run, expected..row.end, "row ({i}, {j}) from {z}");
                let found = index.find(&keys, UVec3::new(i, j, z));
                assert_eq!(
                    found,
                    (run.start < run.end && keys[run.start] == first).then_some(run.start)
                );
            }
        }
    }
}
