//! Tokens → latents → tokens through a [`VaeModel`], blocks batched per stage.
//!
//! Encoding cuts the tokens into macro-blocks ([`Blocks::cut`]), groups them by block
//! resolution and runs the stage's encoder on batches of `batch` blocks; the latent of a block
//! is its posterior mean (the log-variance is kept in the file). Decoding runs the decoder of
//! each block's own stage (the pyramid map M says which) and turns every voxel predicted
//! non-empty into a token ([`tokens_of_prediction`]). A pyramid's allocation map travels with
//! the latents as each block's map cells ([`crate::latents`]); decoding rebuilds the map and
//! drops the tokens a block predicts in cells of another level, so the decoded tokens fit the
//! source's map. Deterministic: blocks keep the order of [`Blocks`], tokens are sorted by level
//! and voxel key as the token format requires.

use std::time::Instant;

use p2v_core::encode::pyramid::BlockMap;
use p2v_core::format::{FORMAT_VERSION, TokenSet};
use p2v_core::geom::grid::pack;
use p2v_core::glam::UVec3;
use p2v_core::{Error, Result};
use serde::Serialize;

use crate::blocks::{Blocks, DecodedToken, IN_CHANNELS, OUT_CHANNELS, tokens_of_prediction};
use crate::latents::{LATENT_FORMAT_VERSION, LatentMeta, Latents};
use crate::model::VaeModel;

/// Blocks per ONNX Runtime call (paper: block batch 64).
pub const DEFAULT_BATCH: usize = 64;

/// Time spent on the blocks of one stage.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StageRun {
    /// Block resolution `R`.
    pub res: u32,
    /// Blocks of this resolution.
    pub blocks: usize,
    /// ONNX Runtime calls.
    pub batches: usize,
    /// Seconds in ONNX Runtime (tensor filling and token extraction excluded).
    pub seconds: f64,
    /// Seconds per full batch of `batch` blocks, extrapolated from the time per block.
    pub seconds_per_batch: f64,
    /// Decoding: tokens predicted in map cells of another level, dropped.
    pub dropped_tokens: usize,
}

fn by_stage(res: &[u32]) -> Vec<(u32, Vec<usize>)> {
    let mut stages: Vec<u32> = res.to_vec();
    stages.sort_unstable();
    stages.dedup();
    stages
        .into_iter()
        .rev()
        .map(|r| (r, (0..res.len()).filter(|&b| res[b] == r).collect()))
        .collect()
}

fn finish(run: &mut StageRun, batch: usize) {
    run.seconds_per_batch =
        if run.blocks > 0 { run.seconds / run.blocks as f64 * batch as f64 } else { 0.0 };
}

/// The macro-block grid for `tokens` and a model with block resolutions `stages`: SPEC §4's
/// `r_max / 32` when the model has a stage for every level's blocks; otherwise, for tokens of
/// one level, blocks of the model's largest stage (`r_max / max(stages)`), so that a model
/// trained on coarse stages only still encodes `pivot-R` tokens.
pub fn choose_blocks_per_axis(meta: &p2v_core::format::TokenMeta, stages: &[u32]) -> Result<u32> {
    let covers = |b: u32| {
        meta.levels
            .iter()
            .all(|&r| crate::blocks::block_resolution(r, b).is_ok_and(|s| stages.contains(&s)))
    };
    if let Some(b) = crate::blocks::default_blocks_per_axis(meta).ok().filter(|&b| covers(b)) {
        return Ok(b);
    }
    match (meta.levels.as_slice(), stages.iter().max()) {
        ([r], Some(&s)) if r.is_multiple_of(s) => Ok(r / s),
        _ => Err(Error::options(format!(
            "the model's stages {stages:?} do not cover the blocks of levels {:?}; give the blocks per axis",
            meta.levels
        ))),
    }
}

/// Cell `c` (`(i S + j) S + k`) of a macro-block of `s³` cells.
fn cell_offset(c: usize, s: u32) -> UVec3 {
    let s = s as usize;
    UVec3::new((c / (s * s)) as u32, ((c / s) % s) as u32, (c % s) as u32)
}

/// The map cells per macro-block edge `S` and every block's cell bits ([`crate::latents`]) of
/// `tokens` cut into `blocks`; `(None, [])` for tokens without an allocation map.
pub fn map_cells(tokens: &TokenSet, blocks: &Blocks) -> Result<(Option<u32>, Vec<u8>)> {
    let Some(map) = &tokens.block_map else {
        return Ok((None, Vec::new()));
    };
    let macro_voxels = tokens.meta.r_max / blocks.blocks_per_axis;
    let cell_voxels = tokens.meta.r_max / map.blocks();
    if cell_voxels == 0 || !macro_voxels.is_multiple_of(cell_voxels) {
        return Err(Error::options(format!(
            "macro-blocks of {macro_voxels} voxels are not made of the allocation map's cells of {cell_voxels}; give fewer blocks per axis"
        )));
    }
    let s = macro_voxels / cell_voxels;
    let n = (s as usize).pow(3);
    let per = n.div_ceil(8);
    let mut cells = vec![0u8; blocks.len() * per];
    for (b, (&index, &level)) in blocks.index.iter().zip(&blocks.level).enumerate() {
        for c in 0..n {
            if map.level(index * s + cell_offset(c, s)) == Some(level) {
                cells[b * per + c / 8] |= 1 << (c % 8);
            }
        }
    }
    Ok((Some(s), cells))
}

/// Encodes `tokens` into latents with `model`, `batch` blocks per call; `model_name` is recorded
/// in the file. `blocks_per_axis`: the macro-block grid (default [`choose_blocks_per_axis`]).
pub fn encode_tokens(
    model: &mut VaeModel,
    model_name: &str,
    tokens: &TokenSet,
    blocks_per_axis: Option<u32>,
    batch: usize,
) -> Result<(Latents, Vec<StageRun>)> {
    tokens.validate()?;
    let batch = batch.max(1);
    let b_axis = match blocks_per_axis {
        Some(b) => b,
        None => choose_blocks_per_axis(&tokens.meta, &model.stages())?,
    };
    let blocks = Blocks::cut(tokens, Some(b_axis))?;
    let (cells_per_axis, cells) = map_cells(tokens, &blocks)?;
    let len = model.latent_len();
    let mut mean = vec![0.0; blocks.len() * len];
    let mut logvar = vec![0.0; blocks.len() * len];
    let mut runs = Vec::new();
    for (res, ids) in by_stage(&blocks.res) {
        let cube = (res as usize).pow(3);
        let mut run = StageRun { res, blocks: ids.len(), ..StageRun::default() };
        for chunk in ids.chunks(batch) {
            let mut input = vec![0.0; chunk.len() * IN_CHANNELS * cube];
            for (row, &b) in chunk.iter().enumerate() {
                blocks.fill_dense(
                    b,
                    &mut input[row * IN_CHANNELS * cube..(row + 1) * IN_CHANNELS * cube],
                );
            }
            let t = Instant::now();
            let (m, lv) = model.encode(res, chunk.len(), &input)?;
            run.seconds += t.elapsed().as_secs_f64();
            run.batches += 1;
            for (row, &b) in chunk.iter().enumerate() {
                mean[b * len..(b + 1) * len].copy_from_slice(&m[row * len..(row + 1) * len]);
                logvar[b * len..(b + 1) * len].copy_from_slice(&lv[row * len..(row + 1) * len]);
            }
        }
        finish(&mut run, batch);
        runs.push(run);
    }
    let latents = Latents {
        meta: LatentMeta {
            format: "p2v-latents".into(),
            version: LATENT_FORMAT_VERSION,
            blocks_per_axis: blocks.blocks_per_axis,
            latent_channels: model.meta.latent_channels,
            latent_res: model.meta.latent_res,
            model: model_name.to_string(),
            cells_per_axis,
            tokens: tokens.meta.clone(),
        },
        mean,
        logvar,
        blocks: blocks.index.clone(),
        block_levels: blocks.level.clone(),
        cells,
    };
    latents.validate()?;
    Ok((latents, runs))
}

/// The allocation map of the decoded tokens and its `block_voxels`. Latents of tokens with a
/// map: the map rebuilt from their map cells (cells no block claims are
/// [`BlockMap::INACTIVE`]). Latents of a pyramid without a map (hand-made files): the
/// latents' own block grid, each block at its level, when no position holds two levels (else
/// none). `(None, None)` for tokens of one level.
pub fn block_map_of(latents: &Latents) -> Result<(Option<BlockMap>, Option<u32>)> {
    let meta = &latents.meta;
    let Some(s) = meta.cells_per_axis else {
        let b = meta.blocks_per_axis;
        let mut map = BlockMap::new(b, vec![BlockMap::INACTIVE; (b as usize).pow(3)])?;
        for (&index, &level) in latents.blocks.iter().zip(&latents.block_levels) {
            if map.level(index).is_some() {
                return Ok((None, None));
            }
            map.set(index, level);
        }
        let pyramid = meta.tokens.levels.len() > 1;
        return Ok(if pyramid { (Some(map), Some(meta.tokens.r_max / b)) } else { (None, None) });
    };
    let m = meta.blocks_per_axis * s;
    let mut map = BlockMap::new(m, vec![BlockMap::INACTIVE; (m as usize).pow(3)])?;
    for (b, (&index, &level)) in latents.blocks.iter().zip(&latents.block_levels).enumerate() {
        for c in 0..(s as usize).pow(3) {
            if latents.has_cell(b, c) {
                let cell = index * s + cell_offset(c, s);
                if map.level(cell).is_some() {
                    return Err(Error::token(format!(
                        "map cell {cell} is claimed by blocks of two levels"
                    )));
                }
                map.set(cell, level);
            }
        }
    }
    Ok((Some(map), meta.tokens.block_voxels))
}

/// Decodes `latents` into tokens with `model`, `batch` blocks per call.
pub fn decode_latents(
    model: &mut VaeModel,
    latents: &Latents,
    batch: usize,
) -> Result<(TokenSet, Vec<StageRun>)> {
    latents.validate()?;
    if latents.latent_len() != model.latent_len() {
        return Err(Error::options(format!(
            "the latents have {} floats per block, the model takes {}",
            latents.latent_len(),
            model.latent_len()
        )));
    }
    let batch = batch.max(1);
    let meta = &latents.meta.tokens;
    let res: Vec<u32> = (0..latents.len()).map(|b| latents.block_res(b)).collect::<Result<_>>()?;
    let len = latents.latent_len();
    let (block_map, block_voxels) = block_map_of(latents)?;
    let mut tokens: Vec<DecodedToken> = Vec::new();
    let mut block_tokens: Vec<DecodedToken> = Vec::new();
    let mut runs = Vec::new();
    for (r, ids) in by_stage(&res) {
        let cube = (r as usize).pow(3);
        let mut run = StageRun { res: r, blocks: ids.len(), ..StageRun::default() };
        for chunk in ids.chunks(batch) {
            let mut input = Vec::with_capacity(chunk.len() * len);
            for &b in chunk {
                input.extend_from_slice(&latents.mean[b * len..(b + 1) * len]);
            }
            let t = Instant::now();
            let pred = model.decode(r, chunk.len(), &input)?;
            run.seconds += t.elapsed().as_secs_f64();
            run.batches += 1;
            for (row, &b) in chunk.iter().enumerate() {
                let level = latents.block_levels[b];
                let grid_res = meta.levels[usize::from(level)];
                block_tokens.clear();
                tokens_of_prediction(
                    &pred[row * OUT_CHANNELS * cube..(row + 1) * OUT_CHANNELS * cube],
                    latents.blocks[b],
                    level,
                    grid_res,
                    r,
                    meta,
                    &mut block_tokens,
                )?;
                let before = tokens.len();
                tokens.extend(block_tokens.iter().filter(|t| {
                    block_map
                        .as_ref()
                        .is_none_or(|m| m.level_of_voxel(t.voxel, grid_res) == Some(level))
                }));
                run.dropped_tokens += block_tokens.len() - (tokens.len() - before);
            }
        }
        finish(&mut run, batch);
        runs.push(run);
    }
    tokens.sort_unstable_by_key(|t| (t.level, pack(t.voxel)));
    let set = TokenSet {
        meta: p2v_core::format::TokenMeta {
            version: FORMAT_VERSION,
            tool_version: env!("CARGO_PKG_VERSION").into(),
            block_voxels,
            ..meta.clone()
        },
        pivots: tokens.iter().map(|t| t.pivot).collect(),
        signs: tokens.iter().map(|t| t.sign).collect(),
        levels: tokens.iter().map(|t| t.level).collect(),
        block_map,
    };
    set.validate()?;
    Ok((set, runs))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn latents(levels: Vec<u32>, blocks: Vec<UVec3>, block_levels: Vec<u8>) -> Latents {
        let k = blocks.len();
        Latents {
            meta: LatentMeta {
                format: "p2v-latents".into(),
                version: LATENT_FORMAT_VERSION,
                blocks_per_axis: 2,
                latent_channels: 1,
                latent_res: 1,
                model: "test".into(),
                cells_per_axis: None,
                tokens: crate::test_token_meta(levels),
            },
            mean: vec![0.0; k],
            logvar: vec![0.0; k],
            blocks,
            block_levels,
            cells: Vec::new(),
        }
    }

    #[test]
    fn pyramids_without_a_map_get_the_latents_grid_and_single_levels_none() {
        let two = vec![UVec3::new(1, 0, 0), UVec3::new(0, 1, 1)];
        assert_eq!(
            block_map_of(&latents(vec![64], two.clone(), vec![0, 0])).expect("map"),
            (None, None)
        );
        let (map, voxels) = block_map_of(&latents(vec![32, 64], two, vec![1, 0])).expect("map");
        let map = map.expect("a pyramid has a map");
        assert_eq!((map.blocks(), voxels), (2, Some(32)));
        let mut want = vec![BlockMap::INACTIVE; 8];
        want[4] = 1; // block (1, 0, 0)
        want[3] = 0; // block (0, 1, 1)
        assert_eq!(map.as_slice(), want);
        let shared = latents(vec![32, 64], vec![UVec3::ONE, UVec3::ONE], vec![0, 1]);
        assert_eq!(block_map_of(&shared).expect("map"), (None, None), "two levels in one place");
    }

    #[test]
    fn map_cells_carry_a_fine_map_through_the_latents() {
        // Levels 32/64, blocks of 32 finest voxels (B = 2) over map cells of 8 (4 per axis):
        // S = 4. Macro-block (1, 0, 0) holds cells of both levels, (0, 1, 1) of level 0 only.
        let mut meta = crate::test_token_meta(vec![32, 64]);
        meta.block_voxels = Some(8);
        let mut map = BlockMap::new(8, vec![BlockMap::INACTIVE; 8 * 8 * 8]).expect("map");
        map.set(UVec3::new(4, 0, 0), 1);
        map.set(UVec3::new(5, 3, 2), 0);
        map.set(UVec3::new(0, 4, 7), 0);
        let at = |v: UVec3, r: f32| (v.as_vec3() + 0.5) / r - 0.5;
        // A level-64 token in cell (4, 0, 0), level-32 ones in cells (5, 3, 2) and (0, 4, 7).
        let pivots = vec![
            at(UVec3::new(33, 1, 1), 64.0),
            at(UVec3::new(21, 13, 9), 32.0),
            at(UVec3::new(1, 17, 29), 32.0),
        ];
        let tokens = TokenSet {
            meta,
            pivots,
            signs: vec![1, -1, 1],
            levels: vec![1, 0, 0],
            block_map: Some(map.clone()),
        };
        tokens.validate().expect("valid tokens");
        let blocks = Blocks::cut(&tokens, Some(2)).expect("cut");
        assert_eq!(blocks.len(), 3, "two levels in (1, 0, 0), one in (0, 1, 1)");
        let (s, cells) = map_cells(&tokens, &blocks).expect("cells");
        assert_eq!((s, cells.len()), (Some(4), 3 * 8));
        let mut latents =
            latents(tokens.meta.levels.clone(), blocks.index.clone(), blocks.level.clone());
        latents.meta.cells_per_axis = s;
        latents.meta.tokens = tokens.meta.clone();
        latents.cells = cells;
        latents.validate().expect("valid latents");
        assert_eq!(block_map_of(&latents).expect("map"), (Some(map), Some(8)));
        let mut clash = latents.clone();
        let other = (0..3).find(|&b| clash.block_levels[b] == 0 && clash.blocks[b] == UVec3::X);
        let other = other.expect("the level-0 block of (1, 0, 0)");
        clash.cells[other * 8] |= 1; // cell (4, 0, 0), already level 1
        assert!(block_map_of(&clash).is_err(), "a cell claimed twice");
    }
}
