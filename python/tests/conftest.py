"""Shared fixtures: torch on one thread (the machine is shared), hand-made token files."""

import numpy as np
import pytest
import torch

from p2v_vae.synthetic import pyramid_sphere, sphere_tokens, write_tokens

torch.set_num_threads(1)


@pytest.fixture
def pyramid_file(tmp_path):
    """The multi-level synthetic sphere (levels 128/256/512, blocks of 8/16/32)."""
    return pyramid_sphere(tmp_path / "sphere.pyramid.p2v")


@pytest.fixture
def pivot_files(tmp_path):
    """Single-level spheres at 512, 256 and 128 of one shape, as the real pivot-R encoder makes."""
    paths = []
    for r in (512, 256, 128):
        t = sphere_tokens(np.array([0.013, -0.021, 0.007]), 0.08, [r], r // 32, lambda *b: 0)
        paths.append(write_tokens(tmp_path / f"ball.pivot-{r}.p2v", t))
    return paths
