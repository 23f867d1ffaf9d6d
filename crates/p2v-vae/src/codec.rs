//! Tokens → latents → tokens through a [`VaeModel`], blocks batched per stage.
//!
//! Encoding cuts the tokens into macro-blocks ([`Blocks::cut`]), groups them by block
//! resolution and runs the stage's encoder on batches of `batch` blocks; the latent of a block
//! is its posterior mean (the log-variance is kept in the file). Decoding runs the decoder of
//! each block's own stage (the pyramid map M says which) and turns every voxel predicted
//! non-empty into a token ([`tokens_of_prediction`]). Deterministic: blocks keep the order of
//! [`Blocks`], tokens are sorted by level and voxel key as the token format requires.

use std::time::Instant;

use p2v_core::encode::pyramid::BlockMap;
use p2v_core::format::{FORMAT_VERSION, TokenSet};
use p2v_core::geom::grid::pack;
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
            tokens: tokens.meta.clone(),
        },
        mean,
        logvar,
        blocks: blocks.index.clone(),
        block_levels: blocks.level.clone(),
    };
    latents.validate()?;
    Ok((latents, runs))
}

/// The allocation map of decoded tokens and its `block_voxels`: for a pyramid (more than one
/// level, or a source file that had a map) the latents' own block grid, each block with a latent
/// at its level and the others [`BlockMap::INACTIVE`]; `(None, None)` for tokens of one level.
/// Every decoded token lies in the block it was decoded from, at that block's level, so the map
/// passes [`TokenSet::validate`].
pub fn block_map_of(latents: &Latents) -> Result<(Option<BlockMap>, Option<u32>)> {
    let meta = &latents.meta.tokens;
    if meta.levels.len() < 2 && meta.block_voxels.is_none() {
        return Ok((None, None));
    }
    let b = latents.meta.blocks_per_axis;
    let mut levels = vec![BlockMap::INACTIVE; (b as usize).pow(3)];
    for (index, &level) in latents.blocks.iter().zip(&latents.block_levels) {
        let flat =
            (index.x as usize * b as usize + index.y as usize) * b as usize + index.z as usize;
        levels[flat] = level;
    }
    Ok((Some(BlockMap::new(b, levels)?), Some(meta.r_max / b)))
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
    let mut tokens: Vec<DecodedToken> = Vec::new();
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
                tokens_of_prediction(
                    &pred[row * OUT_CHANNELS * cube..(row + 1) * OUT_CHANNELS * cube],
                    latents.blocks[b],
                    level,
                    meta.levels[usize::from(level)],
                    r,
                    meta,
                    &mut tokens,
                )?;
            }
        }
        finish(&mut run, batch);
        runs.push(run);
    }
    tokens.sort_unstable_by_key(|t| (t.level, pack(t.voxel)));
    let (block_map, block_voxels) = block_map_of(latents)?;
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
    use p2v_core::glam::UVec3;

    fn latents(levels: Vec<u32>, block_levels: Vec<u8>) -> Latents {
        let blocks = vec![UVec3::new(1, 0, 0), UVec3::new(0, 1, 1)];
        Latents {
            meta: LatentMeta {
                format: "p2v-latents".into(),
                version: LATENT_FORMAT_VERSION,
                blocks_per_axis: 2,
                latent_channels: 1,
                latent_res: 1,
                model: "test".into(),
                tokens: crate::test_token_meta(levels),
            },
            mean: vec![0.0; 2],
            logvar: vec![0.0; 2],
            blocks,
            block_levels,
        }
    }

    #[test]
    fn decoded_pyramids_carry_the_latents_block_map_and_single_levels_none() {
        assert_eq!(block_map_of(&latents(vec![64], vec![0, 0])).expect("map"), (None, None));
        let (map, voxels) = block_map_of(&latents(vec![32, 64], vec![1, 0])).expect("map");
        let map = map.expect("a pyramid has a map");
        assert_eq!(voxels, Some(32));
        assert_eq!(map.blocks(), 2);
        let mut want = vec![BlockMap::INACTIVE; 8];
        want[4] = 1; // block (1, 0, 0)
        want[3] = 0; // block (0, 1, 1)
        assert_eq!(map.as_slice(), want);
    }
}
