//! Closure by construction (SPEC §3) on token sets built from arbitrary bytes: one or two levels
//! (a random block map for two), voxels, pivots anywhere in them and signs as the bytes say.
//! Every set the reader accepts decodes, on its own grid and on one twice as fine (the
//! crossing decode), holes closed or not, to an error or to a mesh with no boundary,
//! non-manifold or misoriented edge.
#![no_main]

use libfuzzer_sys::fuzz_target;
use p2v_core::format::{BlockMap, FORMAT_VERSION, PivotRecord, PlaneRule, SignMode, TokenMeta};
use p2v_core::geom::grid::Grid;
use p2v_core::glam::{UVec3, Vec3};
use p2v_core::{DecodeOptions, Normalization, Stages, TokenSet, decode::decode_with};

/// Largest finest level: decoding allocates row tables of `O(r²)`.
const MAX_RES: u32 = 24;
/// Bytes per token: voxel (2), pivot (3), sign (1).
const TOKEN_BYTES: usize = 6;

/// The token set the bytes describe, if they describe one the reader accepts.
fn token_set(data: &[u8]) -> Option<TokenSet> {
    let (&[res, map_bytes], rest) = data.split_first_chunk::<2>()?;
    let fine = 4 * (1 + u32::from(res) % (MAX_RES / 4));
    // Two levels with a 2³ block map when the first bit says so (`fine / 2` must be even).
    let pyramid = map_bytes & 1 == 1 && fine % 4 == 0;
    let levels = if pyramid { vec![fine / 2, fine] } else { vec![fine] };
    let block_map = pyramid.then(|| {
        let levels = (0..8).map(|b| match (map_bytes >> b) & 3 {
            0 => BlockMap::INACTIVE,
            1 => 0,
            _ => 1,
        });
        BlockMap::new(2, levels.collect()).expect("8 blocks")
    });
    let mut pivots = Vec::new();
    let mut signs = Vec::new();
    let mut token_levels = Vec::new();
    let mut taken = std::collections::HashSet::new();
    for t in rest.chunks_exact(TOKEN_BYTES) {
        let level = usize::from(pyramid && t[5] & 2 != 0);
        let r = levels[level];
        let i = (u32::from(t[0]) | (u32::from(t[1]) << 8)) % (r * r * r);
        let voxel = UVec3::new(i / (r * r), i / r % r, i % r);
        if let Some(map) = &block_map
            && map.level_of_voxel(voxel, r) != Some(level as u8)
        {
            continue;
        }
        // One token per voxel of each level.
        if !taken.insert((level, voxel)) {
            continue;
        }
        let grid = Grid::new(r).ok()?;
        let u = Vec3::new(f32::from(t[2]), f32::from(t[3]), f32::from(t[4])) / 255.0;
        let lo = grid.cell_center(voxel).as_vec3() - 0.5 / r as f32;
        pivots.push(lo + (0.02 + 0.96 * u) / r as f32);
        signs.push(if t[5] & 1 == 1 { 1 } else { -1 });
        token_levels.push(level as u8);
    }
    let set = TokenSet {
        meta: TokenMeta {
            format: "p2v".into(),
            version: FORMAT_VERSION,
            preset: "fuzz".into(),
            levels,
            ratios: vec![],
            r_max: fine,
            margin: 1.0 / 64.0,
            normalization: Normalization::identity(),
            pivot: PivotRecord {
                wall_eps: 1e-3,
                center_eps: 1e-2,
                pocs_iterations: 8,
                sign: SignMode::Pseudonormal,
                plane: PlaneRule::Closest,
            },
            watertight: None,
            block_voxels: pyramid.then_some(fine / 2),
            allocation: None,
            source: None,
            tool_version: "fuzz".into(),
        },
        pivots,
        signs,
        levels: token_levels,
        block_map,
    };
    set.validate().is_ok().then_some(set)
}

fuzz_target!(|data: &[u8]| {
    let Some(set) = token_set(data) else { return };
    for (factor, close_holes) in [(1, false), (2, false), (1, true), (2, true)] {
        let mut opts =
            DecodeOptions { res: Some(set.meta.r_max * factor), normalized: true, ..Default::default() };
        opts.field.close_holes = close_holes;
        let Ok(decoded) = decode_with(&set, &opts, &mut Stages::default()) else { continue };
        let t = decoded.mesh.topology();
        assert_eq!(
            (t.boundary_edges, t.non_manifold_edges, t.misoriented_edges),
            (0, 0, 0),
            "{} tokens at {}, holes closed {close_holes}",
            set.len(),
            set.meta.r_max * factor
        );
    }
});
