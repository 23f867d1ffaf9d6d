"""Hand-made token files: pivot tokens of a sphere, with a chosen level per macro-block.

Used by the tests and as the input of the Rust test vectors: a multi-level (pyramid-like) file
that the real encoder cannot make yet. Frame: the normalized cube; a voxel of level ``r`` is a
token when the sphere's distance from its centre is below half its diagonal; the pivot is the
closest sphere point clamped into the voxel shrunk by ``wall_eps``; the sign is +1 outside.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from safetensors.numpy import save_file

from .blocks import FORMAT_VERSION, META_KEY


def token_meta(levels: list[int], preset: str) -> dict:
    """Metadata in the layout of ``p2v_core::token::TokenMeta``."""
    return {
        "format": "p2v",
        "version": FORMAT_VERSION,
        "preset": preset,
        "levels": list(levels),
        "ratios": [],
        "r_max": max(levels),
        "margin": 1.0 / 64.0,
        "normalization": {"center": [0.0, 0.0, 0.0], "scale": 1.0},
        "pivot": {"wall_eps": 1e-3, "center_eps": 1e-2, "pocs_iterations": 8},
        "source": None,
        "tool_version": "p2v_vae.synthetic",
    }


def sphere_tokens(center, radius: float, levels: list[int], blocks_per_axis: int, block_level) -> dict:
    """Tensors and metadata of a sphere's tokens; ``block_level(bx, by, bz)`` gives the level index
    of each macro-block (``None``: no tokens there)."""
    center = np.asarray(center, dtype=np.float64)
    pivots, signs, lv = [], [], []
    for li, r in enumerate(levels):
        h = 1.0 / r
        lo = (np.floor((center - radius + 0.5) * r) - 2).astype(int).clip(0, r - 1)
        hi = (np.ceil((center + radius + 0.5) * r) + 2).astype(int).clip(0, r)
        ax = [np.arange(lo[a], hi[a]) for a in range(3)]
        idx = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
        c = (idx + 0.5) * h - 0.5
        d = np.linalg.norm(c - center, axis=1)
        keep = np.abs(d - radius) < 0.5 * np.sqrt(3) * h
        res = r // blocks_per_axis
        blk = idx // res
        mine = np.array([block_level(*b) == li for b in blk])
        keep &= mine
        idx, c, d = idx[keep], c[keep], d[keep]
        p = center + (c - center) * (radius / d)[:, None]
        vlo = idx * h - 0.5
        p = np.clip(p, vlo + 1e-3 * h, vlo + (1 - 1e-3) * h)
        pivots.append(p.astype(np.float32))
        signs.append(np.where(d > radius, 1, -1).astype(np.int8))
        lv.append(np.full(len(p), li, dtype=np.uint8))
    return {
        "pivots": np.concatenate(pivots),
        "signs": np.concatenate(signs),
        "levels": np.concatenate(lv),
        "meta": token_meta(levels, "synthetic-sphere"),
    }


def write_tokens(path: str | Path, t: dict) -> Path:
    """Writes a ``.p2v`` file from :func:`sphere_tokens`' dict."""
    path = Path(path)
    save_file(
        {"pivots": t["pivots"], "signs": t["signs"], "levels": t["levels"]},
        str(path),
        metadata={META_KEY: json.dumps(t["meta"])},
    )
    return path


def pyramid_sphere(path: str | Path) -> Path:
    """The multi-level test file: a sphere of radius 0.05 around a corner shared by 8 macro-blocks
    of a 512 grid (16 blocks per axis), the blocks at levels 128, 256 and 512 (8^3, 16^3, 32^3
    voxels per block) in a fixed pattern."""
    pattern = {0: 0, 1: 1, 2: 2, 3: 0, 4: 1, 5: 0, 6: 2, 7: 1}

    def level(bx, by, bz):
        return pattern[(bx % 2) * 4 + (by % 2) * 2 + (bz % 2)]

    corner = np.array([8, 8, 8]) / 16.0 - 0.5 + 1.0 / 512.0 * 0.3
    return write_tokens(path, sphere_tokens(corner, 0.05, [128, 256, 512], 16, level))
