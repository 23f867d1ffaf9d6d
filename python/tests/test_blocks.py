"""Block cutting (SPEC §7) on hand-made multi-level files and on a real pivot file."""

from pathlib import Path

import numpy as np
import pytest

from p2v_vae.blocks import TokenFileError, cut_blocks, read_tokens
from p2v_vae.dataset import BlockDataset
from p2v_vae.synthetic import sphere_tokens, write_tokens

#: A real token file made by `p2v encode spot.obj --preset pivot-64` (see tests/data/README.md).
REAL = Path(__file__).parent / "data" / "spot.pivot-64.p2v"


def check_blocks_reproduce_tokens(tokens, blocks):
    """Every token appears once, in its block, with offset and sign that rebuild its voxel."""
    assert blocks.start[-1] == len(tokens.pivots) == len(blocks.local)
    got = []
    for b in range(len(blocks)):
        r = blocks.levels[blocks.level[b]]
        res = blocks.res[b]
        assert res == r // blocks.blocks_per_axis
        s, e = blocks.start[b], blocks.start[b + 1]
        loc = blocks.local[s:e]
        assert np.all(np.diff(loc) > 0), "tokens of a block sorted by voxel, no duplicates"
        ijk = np.stack([loc // (res * res), (loc // res) % res, loc % res], 1)
        pivots = (blocks.index[b] * res + ijk + blocks.offsets[s:e].astype(np.float64)) / r - 0.5
        got += [(r, int(sg), tuple(p)) for sg, p in zip(blocks.signs[s:e], pivots)]
    want = [(int(r), int(sg), tuple(p)) for r, sg, p in zip(tokens.resolutions, tokens.signs, tokens.pivots.astype(np.float64))]
    got.sort()
    want.sort()
    assert len(got) == len(want)
    for (rg, sg, pg), (rw, sw, pw) in zip(got, want):
        assert rg == rw and sg == sw
        assert np.allclose(pg, pw, rtol=0, atol=OFFSET_ROUNDING / rg)
    assert np.all((blocks.offsets >= 0) & (blocks.offsets < 1))


#: An offset is an f32 in [0, 1): rounding it moves the rebuilt pivot by under 1e-7 voxels.
OFFSET_ROUNDING = 1e-7


def test_multi_level_file_gives_blocks_of_each_level(pyramid_file):
    tokens = read_tokens(pyramid_file)
    blocks = cut_blocks(tokens)
    assert blocks.blocks_per_axis == 16
    assert sorted(set(blocks.res.tolist())) == [8, 16, 32]
    assert len(blocks) == 8 and sorted(map(tuple, blocks.index.tolist())) == sorted(
        (x, y, z) for x in (7, 8) for y in (7, 8) for z in (7, 8)
    )
    # Sorted by level, then block position.
    keys = [(int(l), *map(int, i)) for l, i in zip(blocks.level, blocks.index)]
    assert keys == sorted(keys)
    check_blocks_reproduce_tokens(tokens, blocks)


def test_dense_tensor_layout(pyramid_file):
    tokens = read_tokens(pyramid_file)
    blocks = cut_blocks(tokens)
    b = int(blocks.with_res(16)[0])
    x = blocks.dense([b])
    assert x.shape == (1, 4, 16, 16, 16) and x.dtype == np.float32
    s, e = blocks.start[b], blocks.start[b + 1]
    t = s + 3
    loc = blocks.local[t]
    i, j, k = loc // 256, (loc // 16) % 16, loc % 16
    assert x[0, 3, i, j, k] == blocks.signs[t]
    assert np.array_equal(x[0, :3, i, j, k], blocks.offsets[t])
    assert np.count_nonzero(x[0, 3]) == e - s
    assert np.all(x[0, :3][:, x[0, 3] == 0] == 0), "empty voxels are all zero"


def test_single_level_files_cut_on_one_block_grid(pivot_files):
    """pivot-512/256/128 of one shape with 16 blocks per axis: stages 32, 16 and 8."""
    for path, res in zip(pivot_files, (32, 16, 8)):
        tokens = read_tokens(path)
        own = cut_blocks(tokens)
        assert set(own.res.tolist()) == {32}, "default grid r/32: every block 32^3"
        shared = cut_blocks(tokens, blocks_per_axis=16)
        assert set(shared.res.tolist()) == {res}
        check_blocks_reproduce_tokens(tokens, shared)


def test_block_size_cuts_every_resolution_into_blocks_of_that_size(tmp_path, pivot_files):
    """--block-size 8: pivot-512/256/128 cut 64/32/16 per axis, all stage 8, in one data set."""
    for path in pivot_files:
        tokens = read_tokens(path)
        blocks = cut_blocks(tokens, block_size=8)
        r = int(tokens.meta["r_max"])
        assert blocks.blocks_per_axis == r // 8 and set(blocks.res.tolist()) == {8}
        check_blocks_reproduce_tokens(tokens, blocks)
    data = BlockDataset([str(p) for p in pivot_files], block_size=8)
    assert len(data) == 3 and data.stages() == {8}
    assert all(set(c) == {8} for c in data.counts)
    # Finer grids have more blocks of the same sphere.
    assert data.counts[0][8] > data.counts[1][8] > data.counts[2][8]
    assert data.batch([0, 1, 2], 8, 5, np.random.default_rng(0)).shape == (5, 4, 8, 8, 8)
    grouped = BlockDataset([str(pivot_files[0].parent)], block_size=8)
    assert len(grouped) == 1 and grouped.counts[0][8] == sum(c[8] for c in data.counts)
    with pytest.raises(ValueError, match="not both"):
        cut_blocks(read_tokens(pivot_files[0]), blocks_per_axis=16, block_size=8)
    with pytest.raises(TokenFileError, match="multiple of the block size"):
        cut_blocks(read_tokens(pivot_files[0]), block_size=24)


def test_real_pivot_file():
    tokens = read_tokens(REAL)
    assert tokens.meta["levels"] == [64] and tokens.meta["preset"] == "pivot-64"
    blocks = cut_blocks(tokens)
    assert blocks.blocks_per_axis == 2 and set(blocks.res.tolist()) == {32}
    check_blocks_reproduce_tokens(tokens, blocks)
    assert set(cut_blocks(tokens, 8).res.tolist()) == {8}


def test_a_block_position_holds_one_block_per_level(tmp_path):
    """A budgeted pyramid's map cells are finer than the VAE's macro-blocks: one position can
    hold tokens of two levels, cut into one block of each level's stage."""
    mixed = sphere_tokens(np.zeros(3), 0.05, [256, 512], 16, lambda *b: 0)
    other = sphere_tokens(np.zeros(3), 0.05, [256, 512], 16, lambda *b: 1)
    for k in ("pivots", "signs", "levels"):
        mixed[k] = np.concatenate([mixed[k], other[k]])
    tokens = read_tokens(write_tokens(tmp_path / "mixed.p2v", mixed))
    blocks = cut_blocks(tokens)
    at = {lvl: {tuple(i) for i in blocks.index[blocks.level == lvl]} for lvl in (0, 1)}
    assert at[0] == at[1] and at[0]
    assert set(blocks.res[blocks.level == 0].tolist()) == {16} and set(blocks.res[blocks.level == 1].tolist()) == {32}
    check_blocks_reproduce_tokens(tokens, blocks)


def test_bad_inputs_fail_clearly(tmp_path, pyramid_file):
    tokens = read_tokens(pyramid_file)
    with pytest.raises(TokenFileError, match="gives blocks of"):
        cut_blocks(tokens, blocks_per_axis=3)
    two = sphere_tokens(np.zeros(3), 0.05, [256], 8, lambda *b: 0)
    two["pivots"] = np.concatenate([two["pivots"], two["pivots"][:1]])
    two["signs"] = np.concatenate([two["signs"], two["signs"][:1]])
    two["levels"] = np.concatenate([two["levels"], two["levels"][:1]])
    with pytest.raises(TokenFileError, match="share voxel"):
        cut_blocks(read_tokens(write_tokens(tmp_path / "dup.p2v", two)))
    (tmp_path / "junk.p2v").write_bytes(b"not a token file")
    with pytest.raises(TokenFileError):
        read_tokens(tmp_path / "junk.p2v")
