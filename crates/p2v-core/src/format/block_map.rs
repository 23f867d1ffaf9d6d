//! The allocation map of a pyramid's token file: the level of every macro-block (SPEC §4, §5).
//!
//! The map is part of the `.p2v` format (the `block_map` tensor); the encoder fills it, the
//! decoder reads which level owns a cell from it. Cost: `B³` bytes, one lookup per query.

use glam::UVec3;

use crate::geom::active::VoxelFilter;
use crate::geom::grid::floor_index;

use crate::error::{Error, Result};

/// The allocation map `M`: the level (an index into the token levels) of every macro-block,
/// [`BlockMap::INACTIVE`] for blocks without surface. Stored flat, `x` slowest:
/// block `(x, y, z)` is at `(x B + y) B + z`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BlockMap {
    blocks: u32,
    levels: Vec<u8>,
}

impl BlockMap {
    /// The value of blocks without surface.
    pub const INACTIVE: u8 = u8::MAX;

    /// A map of `blocks³` blocks from its flat levels.
    pub fn new(blocks: u32, levels: Vec<u8>) -> Result<BlockMap> {
        let n = u64::from(blocks).pow(3);
        if blocks == 0 || blocks > 256 || levels.len() as u64 != n {
            return Err(Error::token(format!(
                "a block map of {blocks}³ blocks cannot hold {} entries",
                levels.len()
            )));
        }
        Ok(BlockMap { blocks, levels })
    }

    /// Sets the level of block `b` (inside the map).
    pub fn set(&mut self, b: UVec3, level: u8) {
        let i = self.index(b);
        self.levels[i] = level;
    }

    /// Sets the level of the block at flat index `i` ([`BlockMap::index`] order; inside the
    /// map).
    pub fn set_flat(&mut self, i: usize, level: u8) {
        self.levels[i] = level;
    }

    /// Blocks per axis, `B`.
    pub fn blocks(&self) -> u32 {
        self.blocks
    }

    /// The flat levels (type docs).
    pub fn as_slice(&self) -> &[u8] {
        &self.levels
    }

    /// Flat index of block `b`.
    #[inline]
    pub fn index(&self, b: UVec3) -> usize {
        let n = self.blocks as usize;
        (b.x as usize * n + b.y as usize) * n + b.z as usize
    }

    /// The level of block `b`, `None` when it has no surface.
    #[inline]
    pub fn level(&self, b: UVec3) -> Option<u8> {
        Some(self.levels[self.index(b)]).filter(|&l| l != Self::INACTIVE)
    }

    /// The block that voxel `voxel` of the grid of resolution `res` lies in (`res` a multiple
    /// of `B`).
    #[inline]
    pub fn block_of(&self, voxel: UVec3, res: u32) -> UVec3 {
        voxel / (res / self.blocks)
    }

    /// The block that point `p` (normalized frame) lies in, clamped into the block grid.
    #[inline]
    pub fn block_at(&self, p: glam::Vec3) -> UVec3 {
        let b = f64::from(self.blocks);
        let axis = |x: f32| floor_index((f64::from(x) + 0.5) * b, self.blocks - 1);
        UVec3::new(axis(p.x), axis(p.y), axis(p.z))
    }

    /// The level of the block of voxel `voxel` (grid of resolution `res`).
    #[inline]
    pub fn level_of_voxel(&self, voxel: UVec3, res: u32) -> Option<u8> {
        self.level(self.block_of(voxel, res))
    }

    /// Whether voxel `v` of the grid of resolution `res` lies in a block of level `level` or
    /// within one voxel of one (across a face, edge or corner).
    pub fn near_level(&self, v: UVec3, res: u32, level: u8) -> bool {
        let per = res / self.blocks;
        let lo = v.saturating_sub(UVec3::ONE) / per;
        let hi = ((v + 1) / per).min(UVec3::splat(self.blocks - 1));
        (lo.x..=hi.x).any(|x| {
            (lo.y..=hi.y)
                .any(|y| (lo.z..=hi.z).any(|z| self.level(UVec3::new(x, y, z)) == Some(level)))
        })
    }

    /// [`near_level`](Self::near_level) as a test of voxels of the grid of resolution `res`,
    /// one block lookup per voxel: a block of `level`, or one with no block of `level` around
    /// it, decides for all its voxels, and only in blocks beside one are voxels checked alone.
    /// As a [`VoxelFilter`] it also refuses boxes of voxels in blocks far from the level's, so
    /// that an active-voxel pass skips the triangles there whole.
    pub fn near_level_test(&self, res: u32, level: u8) -> NearLevel<'_> {
        // The blocks of `level` and the blocks beside them, marked from the former: the map
        // holds few blocks of any one level, and visiting every block's 26 neighbours was most
        // of the cost.
        let n = self.blocks as i32;
        let mut class = vec![FAR; self.levels.len()];
        for i in (0..self.levels.len()).filter(|&i| self.levels[i] == level) {
            let b = glam::IVec3::new(i as i32 / (n * n), (i as i32 / n) % n, i as i32 % n);
            for x in (b.x - 1).max(0)..=(b.x + 1).min(n - 1) {
                for y in (b.y - 1).max(0)..=(b.y + 1).min(n - 1) {
                    for z in (b.z - 1).max(0)..=(b.z + 1).min(n - 1) {
                        class[((x * n + y) * n + z) as usize] = BESIDE;
                    }
                }
            }
        }
        for (c, &l) in class.iter_mut().zip(&self.levels) {
            if l == level {
                *c = OF_LEVEL;
            }
        }
        // Tables instead of integer divisions: the test runs for every voxel that a triangle's
        // bounding box touches, which costs more than the overlap tests it saves. Per grid
        // coordinate: its block, and the first and last block within one voxel of it.
        let per = res / self.blocks;
        let top = self.blocks - 1;
        let block: Vec<[u32; 3]> = (0..res)
            .map(|c| [c / per, c.saturating_sub(1) / per, ((c + 1) / per).min(top)])
            .collect();
        NearLevel { map: self, level, class, block }
    }

    /// Active blocks per level, for `levels` levels.
    pub fn blocks_per_level(&self, levels: usize) -> Vec<usize> {
        let mut counts = vec![0; levels];
        for &l in &self.levels {
            if let Some(c) = counts.get_mut(usize::from(l)) {
                *c += 1;
            }
        }
        counts
    }
}

/// The blocks' classes of [`NearLevel`].
const FAR: u8 = 0;
const OF_LEVEL: u8 = 1;
const BESIDE: u8 = 2;

/// The voxels of a grid in a block of one level or within one voxel of one
/// ([`BlockMap::near_level_test`]).
pub struct NearLevel<'a> {
    map: &'a BlockMap,
    level: u8,
    /// Per block: [`FAR`] from every block of the level, [`OF_LEVEL`], or [`BESIDE`] one.
    class: Vec<u8>,
    /// Per grid coordinate: its block, and the first and last block within one voxel of it.
    block: Vec<[u32; 3]>,
}

impl VoxelFilter for NearLevel<'_> {
    fn keeps(&self, v: UVec3) -> bool {
        let [x, y, z] = [v.x, v.y, v.z].map(|c| self.block[c as usize]);
        match self.class[self.map.index(UVec3::new(x[0], y[0], z[0]))] {
            FAR => false,
            BESIDE => (x[1]..=x[2]).any(|i| {
                (y[1]..=y[2]).any(|j| {
                    (z[1]..=z[2]).any(|k| self.map.level(UVec3::new(i, j, k)) == Some(self.level))
                })
            }),
            _ => true,
        }
    }

    /// A voxel it keeps lies in a block of the level or beside one, so a box all of whose
    /// blocks are far holds none.
    fn may_keep(&self, lo: UVec3, hi: UVec3) -> bool {
        let (a, b) = ([lo.x, lo.y, lo.z], [hi.x, hi.y, hi.z]);
        let (a, b) = (a.map(|c| self.block[c as usize][0]), b.map(|c| self.block[c as usize][0]));
        (a[0]..=b[0]).any(|i| {
            (a[1]..=b[1]).any(|j| {
                (a[2]..=b[2]).any(|k| self.class[self.map.index(UVec3::new(i, j, k))] != FAR)
            })
        })
    }
}
