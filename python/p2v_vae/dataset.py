"""A set of token files, indexed by pyramid stage, and the block batches of training.

Input: ``.p2v`` files (or folders of them). Each file is one *shape* unless several files are
grouped as one (see :func:`find_token_files`): a pyramid file (levels {128, 256, 512}) holds blocks
of all three stages; for single-level ``pivot-R`` files, the paper's per-level token sets
``{T_r}`` of one mesh can be given as ``pivot-512``, ``pivot-256`` and ``pivot-128`` files cut
with one block grid (``blocks_per_axis = 16``), which gives the same mesh blocks at stages
32, 16 and 8, or with one block size (``block_size = 8``: ``r / 8`` blocks per axis in each
file), which gives stage-8 blocks of every file.

A step draws the blocks of one stage from a mini-batch of shapes (paper: 2 shapes, 64 blocks);
when those shapes have no block of that stage, the blocks come from other shapes that do.
Cut shapes are kept in a cache of ``cache_shapes`` entries (each about 16 bytes per token).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np

from .blocks import Blocks, TokenFileError, cut_blocks, read_tokens


def find_token_files(paths: list[str]) -> list[list[Path]]:
    """The shapes of ``paths``: each ``.p2v`` file given is one shape; a folder contributes its
    ``.p2v`` files, grouped into one shape per stem before the first ``.`` (so
    ``spot.pivot-512.p2v`` and ``spot.pivot-256.p2v`` are one shape). Sorted, so the order does
    not depend on the file system."""
    shapes: list[list[Path]] = []
    for p in map(Path, paths):
        if p.is_dir():
            groups: dict[str, list[Path]] = {}
            for f in sorted(p.glob("*.p2v")):
                groups.setdefault(f.name.split(".")[0], []).append(f)
            shapes.extend(groups[k] for k in sorted(groups))
        elif p.is_file():
            shapes.append([p])
        else:
            raise FileNotFoundError(f"no token file or folder {p}")
    if not shapes:
        raise FileNotFoundError(f"no .p2v files in {paths}")
    return shapes


def cut_shape(files: list[Path], blocks_per_axis: int | None, block_size: int | None = None) -> list[Blocks]:
    """The blocks of one shape's files."""
    return [cut_blocks(read_tokens(f), blocks_per_axis, block_size) for f in files]


class BlockDataset:
    """Token files indexed by stage; draws dense block batches."""

    def __init__(
        self,
        paths: list[str],
        blocks_per_axis: int | None = None,
        cache_shapes: int = 256,
        block_size: int | None = None,
    ):
        self.shapes = find_token_files(paths)
        self.blocks_per_axis = blocks_per_axis
        self.block_size = block_size
        self.cache_shapes = cache_shapes
        self._cache: OrderedDict[int, list[Blocks]] = OrderedDict()
        # Blocks per stage of every shape: one pass over the files.
        self.counts: list[dict[int, int]] = []
        for s in range(len(self.shapes)):
            counts: dict[int, int] = {}
            for blocks in self._get(s):
                for r, c in zip(*np.unique(blocks.res, return_counts=True)):
                    counts[int(r)] = counts.get(int(r), 0) + int(c)
            self.counts.append(counts)

    def __len__(self) -> int:
        return len(self.shapes)

    def stages(self) -> set[int]:
        """Block resolutions present anywhere in the set."""
        return {r for c in self.counts for r in c}

    def shapes_with(self, res: int) -> list[int]:
        """Shapes that have blocks of resolution ``res``."""
        return [s for s, c in enumerate(self.counts) if c.get(res, 0)]

    def _get(self, shape: int) -> list[Blocks]:
        if shape in self._cache:
            self._cache.move_to_end(shape)
            return self._cache[shape]
        try:
            blocks = cut_shape(self.shapes[shape], self.blocks_per_axis, self.block_size)
        except TokenFileError as e:
            raise TokenFileError(f"shape {[str(f) for f in self.shapes[shape]]}: {e}") from e
        if self.cache_shapes:
            self._cache[shape] = blocks
            while len(self._cache) > self.cache_shapes:
                self._cache.popitem(last=False)
        return blocks

    def batch(self, shapes: list[int], res: int, count: int, rng: np.random.Generator) -> np.ndarray:
        """Up to ``count`` random blocks of resolution ``res`` of ``shapes`` as ``[n, 4, R, R, R]``;
        if the shapes have none, ``count`` blocks drawn (with replacement) from shapes that do."""
        pool = [(s, f, b) for s in shapes for f, blocks in enumerate(self._get(s)) for b in blocks.with_res(res)]
        if pool:
            pick = rng.choice(len(pool), size=min(count, len(pool)), replace=False)
        else:
            others = self.shapes_with(res)
            if not others:
                raise ValueError(f"no shape has blocks of {res}^3")
            pool = [(s, f, b) for s in others for f, blocks in enumerate(self._get(s)) for b in blocks.with_res(res)]
            pick = rng.choice(len(pool), size=count, replace=True)
        picked = [pool[i] for i in sorted(pick)]
        return np.concatenate([self._get(s)[f].dense(np.array([b])) for s, f, b in picked])

    def fixed_blocks(self, res: int, count: int, seed: int) -> np.ndarray | None:
        """A deterministic sample of up to ``count`` blocks of resolution ``res`` (validation)."""
        shapes = self.shapes_with(res)
        if not shapes:
            return None
        return self.batch(shapes, res, count, np.random.default_rng(seed))
