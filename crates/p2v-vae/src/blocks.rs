//! Tokens → macro-block tensors (SPEC §4, §7), and block predictions → tokens.
//!
//! Input: a [`TokenSet`](p2v_core::TokenSet) (normalized frame `[-0.5, 0.5]³`). The
//! macro-block grid has `B` blocks per axis (default `r_max / 32`); a block at level `r` holds
//! `R = r / B` voxels per axis, `R` in {4, 8, 16, 32}, and the tokens of level `r` whose voxel
//! `v = floor((p + 0.5) r)` has `v / R` equal to the block index. Its tensor is `[4, R, R, R]`
//! f32, indexed `[channel, i, j, k]` with `(i, j, k) = v % R` along (x, y, z): channels 0–2 the
//! pivot's offset inside its voxel from the voxel's min corner in voxel units (`[0, 1)`),
//! channel 3 the sign; voxels without a token are zero (sign 0).
//!
//! The twin of `python/p2v_vae/blocks.py`, which must be kept in sync: the offset is computed in
//! f64 as `t = (p as f64 + 0.5) · r`, `offset = (t − floor t) as f32`, so both give the same bits;
//! blocks are sorted by (level, block x, y, z), a block's tokens by linear voxel index
//! `(i R + j) R + k`. The test vectors shipped with the model check it.
//!
//! Cost: `O(N log N)` for `N` tokens (one sort); a dense block costs `4 R³` floats.

use glam::{DVec3, UVec3, Vec3};
use p2v_core::encode::pivot::feasible_pivot;
use p2v_core::format::TokenMeta;
use p2v_core::geom::grid::Grid;
use p2v_core::{Error, Result};

/// Voxels per block axis at the finest stage (SPEC §4: `R_max`).
pub const R_MAX: u32 = 32;
/// Block resolutions the model has branches for (paper table 7).
pub const BLOCK_RESOLUTIONS: [u32; 4] = [32, 16, 8, 4];
/// Channels of a block tensor: 3 offsets + sign.
pub const IN_CHANNELS: usize = 4;
/// Channels of a block prediction: 3 offsets + logits of the sign classes (−1, 0, +1).
pub const OUT_CHANNELS: usize = 6;

/// SPEC §4: `B = r_max / R_max` blocks per axis.
pub fn default_blocks_per_axis(meta: &TokenMeta) -> Result<u32> {
    if !meta.r_max.is_multiple_of(R_MAX) {
        return Err(Error::options(format!(
            "r_max {} is not a multiple of {R_MAX}: give the blocks per axis",
            meta.r_max
        )));
    }
    Ok(meta.r_max / R_MAX)
}

/// The block resolution `R = r / B` of level `r`, checked against [`BLOCK_RESOLUTIONS`].
pub fn block_resolution(r: u32, blocks_per_axis: u32) -> Result<u32> {
    if blocks_per_axis == 0 || !r.is_multiple_of(blocks_per_axis) {
        return Err(Error::options(format!(
            "level {r} is not a multiple of {blocks_per_axis} blocks per axis"
        )));
    }
    let res = r / blocks_per_axis;
    if !BLOCK_RESOLUTIONS.contains(&res) {
        return Err(Error::options(format!(
            "level {r} with {blocks_per_axis} blocks per axis gives blocks of {res} voxels; the model takes 4, 8, 16 or 32"
        )));
    }
    Ok(res)
}

/// The active macro-blocks of a token set, in sparse form.
///
/// Block `b` has level `level[b]` (index into the token levels), block index `index[b]` and
/// resolution `res[b]`; its tokens are `start[b]..start[b + 1]` of `local` (linear voxel index
/// inside the block), `offsets` and `signs`.
#[derive(Debug, Clone, PartialEq)]
pub struct Blocks {
    /// Macro-blocks per axis, `B`.
    pub blocks_per_axis: u32,
    /// Block index per block (block-grid units).
    pub index: Vec<UVec3>,
    /// Level index per block.
    pub level: Vec<u8>,
    /// Voxels per axis per block, `R`.
    pub res: Vec<u32>,
    /// Token ranges, `len() + 1` entries.
    pub start: Vec<usize>,
    /// Linear voxel index inside the block, per token.
    pub local: Vec<u32>,
    /// Offset of the pivot from its voxel's min corner, voxel units in `[0, 1)`, per token.
    pub offsets: Vec<[f32; 3]>,
    /// Sign per token (+1 outside, −1 inside).
    pub signs: Vec<i8>,
}

impl Blocks {
    /// Cuts the tokens of `tokens` into blocks, `blocks_per_axis` per axis (default
    /// `r_max / 32`). A block position may hold one block per level: a budgeted pyramid's
    /// allocation map has cells finer than the VAE's macro-blocks (8 finest voxels per edge
    /// against 32), so one macro-block can hold tokens of several levels, each level's a block of
    /// its own stage. Fails when a level gives an unsupported block size or two tokens share a
    /// voxel.
    pub fn cut(tokens: &p2v_core::TokenSet, blocks_per_axis: Option<u32>) -> Result<Blocks> {
        let meta = &tokens.meta;
        let b_axis = match blocks_per_axis {
            Some(b) => b,
            None => default_blocks_per_axis(meta)?,
        };
        let res_of: Vec<u32> =
            meta.levels.iter().map(|&r| block_resolution(r, b_axis)).collect::<Result<_>>()?;
        struct Entry {
            level: u8,
            pos_key: u64,
            local: u32,
            block: UVec3,
            offset: [f32; 3],
            sign: i8,
        }
        let b64 = u64::from(b_axis);
        let mut entries: Vec<Entry> = Vec::with_capacity(tokens.len());
        for t in 0..tokens.len() {
            let level = tokens.levels[t];
            let r = meta.levels[usize::from(level)];
            let res = res_of[usize::from(level)];
            let (vox, offset) = voxel_and_offset(tokens.pivots[t], r);
            let block = vox / res;
            let l = vox % res;
            entries.push(Entry {
                level,
                pos_key: (u64::from(block.x) * b64 + u64::from(block.y)) * b64 + u64::from(block.z),
                local: (l.x * res + l.y) * res + l.z,
                block,
                offset,
                sign: tokens.signs[t],
            });
        }
        entries.sort_unstable_by_key(|e| (e.level, e.pos_key, e.local));
        let mut blocks = Blocks {
            blocks_per_axis: b_axis,
            index: Vec::new(),
            level: Vec::new(),
            res: Vec::new(),
            start: Vec::new(),
            local: Vec::with_capacity(entries.len()),
            offsets: Vec::with_capacity(entries.len()),
            signs: Vec::with_capacity(entries.len()),
        };
        for (n, e) in entries.iter().enumerate() {
            let new_block = n == 0 || {
                let p = &entries[n - 1];
                (p.level, p.pos_key) != (e.level, e.pos_key)
            };
            if new_block {
                blocks.index.push(e.block);
                blocks.level.push(e.level);
                blocks.res.push(res_of[usize::from(e.level)]);
                blocks.start.push(n);
            } else if entries[n - 1].local == e.local {
                return Err(Error::token(format!(
                    "two tokens share voxel {} of a block at level {}",
                    e.local,
                    meta.levels[usize::from(e.level)]
                )));
            }
            blocks.local.push(e.local);
            blocks.offsets.push(e.offset);
            blocks.signs.push(e.sign);
        }
        blocks.start.push(entries.len());
        Ok(blocks)
    }

    /// Number of blocks.
    pub fn len(&self) -> usize {
        self.level.len()
    }

    /// Whether there are no blocks.
    pub fn is_empty(&self) -> bool {
        self.level.is_empty()
    }

    /// Writes block `b`'s dense `[4, R, R, R]` tensor into `out` (length `4 R³`), zeros first.
    pub fn fill_dense(&self, b: usize, out: &mut [f32]) {
        let r = self.res[b] as usize;
        let cube = r * r * r;
        debug_assert_eq!(out.len(), IN_CHANNELS * cube);
        out.fill(0.0);
        for t in self.start[b]..self.start[b + 1] {
            let l = self.local[t] as usize;
            for (c, &o) in self.offsets[t].iter().enumerate() {
                out[c * cube + l] = o;
            }
            out[3 * cube + l] = f32::from(self.signs[t]);
        }
    }
}

/// The voxel of pivot `p` (normalized frame) on the grid of resolution `r` and the pivot's
/// offset from the voxel's min corner in voxel units, computed as the Python twin does.
#[inline]
pub fn voxel_and_offset(p: Vec3, r: u32) -> (UVec3, [f32; 3]) {
    let rf = f64::from(r);
    let t = (p.as_dvec3() + 0.5) * rf;
    let v = t.floor().clamp(DVec3::ZERO, DVec3::splat(rf - 1.0));
    let o = t - v;
    (v.as_uvec3(), [o.x as f32, o.y as f32, o.z as f32])
}

/// Index of the largest of three logits (the first on ties): 0 = sign −1, 1 = empty, 2 = +1.
#[inline]
fn sign_class(l: [f32; 3]) -> usize {
    let mut best = 0;
    for c in 1..3 {
        if l[c] > l[best] {
            best = c;
        }
    }
    best
}

/// One decoded token: its level index, voxel and pivot (normalized frame) and sign.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecodedToken {
    /// Level index.
    pub level: u8,
    /// Voxel on the level's grid.
    pub voxel: UVec3,
    /// Pivot, normalized frame, strictly inside its voxel.
    pub pivot: Vec3,
    /// +1 outside, −1 inside.
    pub sign: i8,
}

/// The tokens of one block prediction `[6, R, R, R]` (block `index` of level `level`, grid
/// resolution `r`, `R` voxels per block axis): every voxel whose sign class is not "empty"
/// becomes a token whose pivot is the predicted offset made feasible by the encoder's own rule
/// ([`feasible_pivot`]: inside the voxel shrunk by `wall_eps`, at least `center_eps · h` from
/// the centre, keeping the predicted plane's normal). Appends to `out` in voxel order.
pub fn tokens_of_prediction(
    pred: &[f32],
    index: UVec3,
    level: u8,
    r: u32,
    res: u32,
    meta: &TokenMeta,
    out: &mut Vec<DecodedToken>,
) -> Result<()> {
    let grid = Grid::new(r)?;
    let n = res as usize;
    let cube = n * n * n;
    debug_assert_eq!(pred.len(), OUT_CHANNELS * cube);
    let h = grid.h();
    for l in 0..cube {
        let class = sign_class([pred[3 * cube + l], pred[4 * cube + l], pred[5 * cube + l]]);
        if class == 1 {
            continue;
        }
        let ijk = UVec3::new((l / (n * n)) as u32, ((l / n) % n) as u32, (l % n) as u32);
        let voxel = index * res + ijk;
        let lo = grid.vertex_pos(voxel);
        let c = grid.cell_center(voxel);
        let o = DVec3::new(
            f64::from(pred[l]),
            f64::from(pred[cube + l]),
            f64::from(pred[2 * cube + l]),
        );
        let p0 = lo + o * h;
        let s: f32 = if class == 2 { 1.0 } else { -1.0 };
        // The normal the decoder would read from the raw prediction.
        let n_out = (f64::from(s) * (c - p0)).try_normalize().unwrap_or(DVec3::Z);
        let (p, _) = feasible_pivot(c, p0, s, n_out, lo, h, &meta.pivot.into());
        out.push(DecodedToken { level, voxel, pivot: p.as_vec3(), sign: s as i8 });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use p2v_core::format::TokenSet;

    fn tokens(levels: Vec<u32>, pivots: Vec<Vec3>, token_levels: Vec<u8>) -> TokenSet {
        let n = pivots.len();
        TokenSet {
            meta: crate::test_token_meta(levels),
            pivots,
            signs: (0..n).map(|i| if i % 2 == 0 { 1 } else { -1 }).collect(),
            levels: token_levels,
            block_map: None,
        }
    }

    #[test]
    fn tokens_land_in_their_block_with_their_offset() {
        // Level 64, B = 2: blocks of 32³. Voxel (33, 2, 31) is block (1, 0, 0), local (1, 2, 31).
        let h = 1.0 / 64.0;
        let p =
            Vec3::new((33.25 * h - 0.5) as f32, (2.5 * h - 0.5) as f32, (31.75 * h - 0.5) as f32);
        let t = tokens(vec![64], vec![p, Vec3::ZERO], vec![0, 0]);
        let b = Blocks::cut(&t, None).expect("cut");
        assert_eq!(b.blocks_per_axis, 2);
        assert_eq!(b.index, [UVec3::new(1, 0, 0), UVec3::new(1, 1, 1)]);
        assert_eq!(b.local[0], (32 + 2) * 32 + 31);
        for (got, want) in b.offsets[0].iter().zip([0.25, 0.5, 0.75]) {
            assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        }
        let mut dense = vec![1.0; IN_CHANNELS * 32 * 32 * 32];
        b.fill_dense(0, &mut dense);
        let cube = 32 * 32 * 32;
        assert_eq!(dense[3 * cube + b.local[0] as usize], 1.0);
        assert_eq!(dense.iter().filter(|&&x| x != 0.0).count(), 4);
    }

    #[test]
    fn bad_block_grids_fail_and_two_levels_in_one_place_are_two_blocks() {
        let t = tokens(vec![64], vec![Vec3::ZERO], vec![0]);
        assert!(Blocks::cut(&t, Some(3)).is_err());
        assert!(Blocks::cut(&t, Some(32)).is_err(), "blocks of 2 voxels");
        let mixed = tokens(vec![32, 64], vec![Vec3::splat(0.01), Vec3::splat(0.02)], vec![0, 1]);
        let b = Blocks::cut(&mixed, Some(2)).expect("two levels in one place");
        assert_eq!(b.index, [UVec3::ONE, UVec3::ONE]);
        assert_eq!(
            (b.level.as_slice(), b.res.as_slice()),
            ([0, 1].as_slice(), [16, 32].as_slice())
        );
        let dup = tokens(vec![64], vec![Vec3::splat(0.001), Vec3::splat(0.002)], vec![0, 0]);
        assert!(Blocks::cut(&dup, None).is_err());
    }

    #[test]
    fn predictions_become_feasible_tokens_of_their_voxels() {
        let meta = tokens(vec![64], vec![Vec3::ZERO], vec![0]).meta;
        let res = 4u32;
        let cube = 64;
        let mut pred = vec![0.0f32; OUT_CHANNELS * cube];
        let logits = |pred: &mut Vec<f32>, l: usize, c: [f32; 3]| {
            for (k, v) in c.into_iter().enumerate() {
                pred[(3 + k) * cube + l] = v;
            }
        };
        for l in 0..cube {
            logits(&mut pred, l, [0.0, 1.0, 0.0]);
        }
        // Voxel 5: inside, offset (0.2, 0.3, 0.4). Voxel 9: outside, offset outside [0, 1]
        // (clamped onto the shrunk box). Voxel 12: on the centre (pushed off it).
        logits(&mut pred, 5, [2.0, 1.0, 0.0]);
        pred[5] = 0.2;
        pred[cube + 5] = 0.3;
        pred[2 * cube + 5] = 0.4;
        logits(&mut pred, 9, [0.0, 1.0, 3.0]);
        pred[9] = 1.7;
        pred[cube + 9] = -0.4;
        pred[2 * cube + 9] = 0.5;
        logits(&mut pred, 12, [0.0, 1.0, 3.0]);
        for c in 0..3 {
            pred[c * cube + 12] = 0.5;
        }
        let mut out = Vec::new();
        tokens_of_prediction(&pred, UVec3::new(1, 0, 2), 0, 64, res, &meta, &mut out)
            .expect("tokens");
        assert_eq!(out.len(), 3);
        let grid = Grid::new(64).expect("grid");
        for t in &out {
            assert_eq!(grid.cell_of(t.pivot), t.voxel, "pivot in its voxel");
            assert!((grid.cell_center(t.voxel) - t.pivot.as_dvec3()).length() > 0.5e-2 * grid.h());
        }
        assert_eq!(out[0].voxel, UVec3::new(4, 1, 9));
        assert_eq!(out[0].sign, -1);
        assert_eq!((out[1].sign, out[2].sign), (1, 1));
        let (_, o) = voxel_and_offset(out[0].pivot, 64);
        assert!((o[0] - 0.2).abs() < 1e-4 && (o[2] - 0.4).abs() < 1e-4);
    }
}
