"""Token file -> macro-block tensors (SPEC §4, §7).

Input: a ``.p2v`` file (safetensors: ``pivots`` f32 [N,3] in the normalized cube
[-0.5, 0.5]^3, ``signs`` i8 [N] (+1 outside, -1 inside), ``levels`` u8 [N] indexing
``meta.levels``). Output: the active macro-blocks, each with the tokens that lie in it.

Frame and units. A token of level ``r`` lies in voxel ``v = floor((p + 0.5) * r)`` (grid index).
The macro-block grid has ``B`` blocks per axis (default ``r_max / 32``); a block at level ``r``
holds ``R = r / B`` voxels per axis, ``R`` in {4, 8, 16, 32}; its tokens are those of level ``r``
with ``v // R`` equal to the block index. A block's tensor is ``[4, R, R, R]`` indexed
``[channel, i, j, k]`` with ``(i, j, k) = v % R`` along (x, y, z); channels 0-2 are the pivot's
offset inside its voxel relative to the voxel's min corner, in voxel units ([0, 1)^3), channel 3
is the sign; voxels without a token are all zero (sign 0).

Exactness. The offset is computed in float64 as ``t = (float64(p) + 0.5) * r``,
``offset = float32(t - floor(t))``, the same operations as the Rust twin
(``crates/p2v-vae/src/blocks.rs``, which must be kept in sync), so both give identical bits.

Order. Blocks are sorted by (level index, block x, y, z); the tokens of a block by their linear
voxel index ``(i * R + j) * R + k``.

Cost: O(N log N) for N tokens (one sort).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file

#: Voxels per block axis at the finest stage (SPEC §4: R_max).
R_MAX = 32
#: Block resolutions the model has branches for (paper table 7: inputs 32/16/8/4).
BLOCK_RESOLUTIONS = (32, 16, 8, 4)
#: The safetensors metadata key of token files.
META_KEY = "p2v"
#: The only token format version this reader accepts (``p2v_core::token::FORMAT_VERSION``).
FORMAT_VERSION = 1


class TokenFileError(ValueError):
    """A token file that cannot be read or cut into blocks."""


@dataclass
class Tokens:
    """The content of one ``.p2v`` file."""

    pivots: np.ndarray  # f32 [N, 3], normalized frame
    signs: np.ndarray  # i8 [N], +1 outside / -1 inside
    levels: np.ndarray  # u8 [N], index into meta["levels"]
    meta: dict

    @property
    def resolutions(self) -> np.ndarray:
        """The grid resolution of every token, int64 [N]."""
        return np.asarray(self.meta["levels"], dtype=np.int64)[self.levels.astype(np.int64)]


def read_tokens(path: str | Path) -> Tokens:
    """Reads and checks a ``.p2v`` file (the checks of ``TokenSet::validate`` that cutting needs)."""
    path = Path(path)
    try:
        tensors = load_file(str(path))
        with safe_open(str(path), "np") as f:
            header = f.metadata() or {}
    except Exception as e:  # safetensors raises several types for broken files
        raise TokenFileError(f"{path}: not a readable safetensors file: {e}") from e
    if META_KEY not in header:
        raise TokenFileError(f"{path}: no p2v metadata: not a p2v token file")
    meta = json.loads(header[META_KEY])
    if meta.get("format") != "p2v" or meta.get("version") != FORMAT_VERSION:
        raise TokenFileError(
            f"{path}: token format {meta.get('format')!r} version {meta.get('version')} "
            f"is not supported (this reader reads p2v version {FORMAT_VERSION})"
        )
    try:
        pivots, signs, levels = tensors["pivots"], tensors["signs"], tensors["levels"]
    except KeyError as e:
        raise TokenFileError(f"{path}: missing tensor {e}") from e
    n = len(pivots)
    if (
        pivots.dtype != np.float32
        or pivots.shape != (n, 3)
        or signs.dtype != np.int8
        or signs.shape != (n,)
        or levels.dtype != np.uint8
        or levels.shape != (n,)
    ):
        raise TokenFileError(f"{path}: tensors have the wrong dtypes or shapes")
    if n and (levels.max() >= len(meta["levels"]) or not np.all(np.abs(pivots) < 0.5)):
        raise TokenFileError(f"{path}: a level index or pivot is out of range")
    if n and not np.all((signs == 1) | (signs == -1)):
        raise TokenFileError(f"{path}: a sign is not ±1")
    return Tokens(pivots=pivots, signs=signs, levels=levels, meta=meta)


def default_blocks_per_axis(meta: dict) -> int:
    """SPEC §4: ``B = r_max / R_max``."""
    r_max = int(meta["r_max"])
    if r_max % R_MAX:
        raise TokenFileError(f"r_max {r_max} is not a multiple of {R_MAX}: give blocks_per_axis")
    return r_max // R_MAX


@dataclass
class Blocks:
    """The active macro-blocks of one token file, in sparse form.

    Block ``b`` has level ``level[b]`` (index into ``levels``), block index ``index[b]`` and
    resolution ``res[b]``; its tokens are ``start[b]:start[b + 1]`` of ``local`` (linear voxel
    index inside the block), ``offsets`` and ``signs``.
    """

    blocks_per_axis: int
    levels: list[int]  # grid resolution per level index
    index: np.ndarray  # int32 [K, 3]
    level: np.ndarray  # uint8 [K]
    res: np.ndarray  # int32 [K]
    start: np.ndarray  # int64 [K + 1]
    local: np.ndarray  # int32 [N]
    offsets: np.ndarray  # f32 [N, 3], voxel units in [0, 1)
    signs: np.ndarray  # i8 [N]

    def __len__(self) -> int:
        return len(self.level)

    def with_res(self, r: int) -> np.ndarray:
        """Indices of the blocks whose resolution is ``r``."""
        return np.flatnonzero(self.res == r)

    def dense(self, which: np.ndarray) -> np.ndarray:
        """The ``[len(which), 4, R, R, R]`` float32 tensor of blocks ``which`` (all of one ``R``)."""
        which = np.asarray(which, dtype=np.int64)
        rs = np.unique(self.res[which])
        if len(rs) != 1:
            raise ValueError(f"blocks of several resolutions {rs.tolist()} in one batch")
        r = int(rs[0])
        out = np.zeros((len(which), 4, r * r * r), dtype=np.float32)
        for row, b in enumerate(which):
            s, e = self.start[b], self.start[b + 1]
            loc = self.local[s:e]
            out[row, 0:3, loc] = self.offsets[s:e]
            out[row, 3, loc] = self.signs[s:e]
        return out.reshape(len(which), 4, r, r, r)


def cut_blocks(tokens: Tokens, blocks_per_axis: int | None = None, block_size: int | None = None) -> Blocks:
    """Cuts ``tokens`` into macro-blocks of ``blocks_per_axis`` per axis (default r_max / 32).

    ``block_size`` (voxels of the finest level, instead of ``blocks_per_axis``) gives
    ``r_max / block_size`` blocks per axis, whatever the file's resolution: ``block_size = 8``
    cuts a ``pivot-128`` file 16 per axis and a ``pivot-512`` file 64 per axis.

    A block position may hold one block per level: a budgeted pyramid's allocation map has
    cells finer than the VAE's macro-blocks (8 finest voxels per edge against 32), so one
    macro-block can hold tokens of several levels, each level's a block of its own stage.

    Fails when a level is not a multiple of ``blocks_per_axis`` or gives a block resolution the
    model has no branch for, or when two tokens share a voxel.
    """
    if block_size is not None:
        if blocks_per_axis is not None:
            raise ValueError("give blocks_per_axis or block_size, not both")
        r_max = int(tokens.meta["r_max"])
        if block_size <= 0 or r_max % block_size:
            raise TokenFileError(f"r_max {r_max} is not a multiple of the block size {block_size}")
        blocks_per_axis = r_max // block_size
    b_axis = default_blocks_per_axis(tokens.meta) if blocks_per_axis is None else blocks_per_axis
    levels = [int(r) for r in tokens.meta["levels"]]
    for r in levels:
        if r % b_axis or r // b_axis not in BLOCK_RESOLUTIONS:
            raise TokenFileError(
                f"level {r} with {b_axis} blocks per axis gives blocks of {r / b_axis} voxels; "
                f"the model takes {sorted(BLOCK_RESOLUTIONS)}"
            )
    r_tok = tokens.resolutions
    t = (tokens.pivots.astype(np.float64) + 0.5) * r_tok[:, None].astype(np.float64)
    vox = np.clip(np.floor(t), 0, (r_tok - 1)[:, None]).astype(np.int64)
    offsets = (t - vox).astype(np.float32)
    res = r_tok // b_axis
    blk = vox // res[:, None]
    loc3 = vox % res[:, None]
    local = (loc3[:, 0] * res + loc3[:, 1]) * res + loc3[:, 2]
    pos_key = (blk[:, 0] * b_axis + blk[:, 1]) * b_axis + blk[:, 2]
    lvl = tokens.levels.astype(np.int64)
    order = np.lexsort((local, pos_key, lvl))
    lvl, pos_key, local = lvl[order], pos_key[order], local[order]
    offsets, signs, blk, res = offsets[order], tokens.signs[order], blk[order], res[order]

    n = len(order)
    new_block = np.ones(n, dtype=bool)
    if n:
        new_block[1:] = (lvl[1:] != lvl[:-1]) | (pos_key[1:] != pos_key[:-1])
        dup = ~new_block[1:] & (local[1:] == local[:-1])
        if dup.any():
            i = int(np.flatnonzero(dup)[0])
            raise TokenFileError(f"two tokens share voxel {local[i]} of a block at level {levels[lvl[i]]}")
    first = np.flatnonzero(new_block)
    key_levels = lvl[first]
    return Blocks(
        blocks_per_axis=b_axis,
        levels=levels,
        index=blk[first].astype(np.int32).reshape(-1, 3),
        level=key_levels.astype(np.uint8),
        res=res[first].astype(np.int32),
        start=np.append(first, n).astype(np.int64),
        local=local.astype(np.int32),
        offsets=offsets.reshape(-1, 3),
        signs=signs.astype(np.int8),
    )
