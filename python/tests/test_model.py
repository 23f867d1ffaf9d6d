"""Shapes of every stage of the network (paper tables 7-8)."""

import pytest
import torch

from p2v_vae.model import (
    PAPER_DECODER_WIDTHS,
    PAPER_ENCODER_WIDTHS,
    ModelConfig,
    PyramidVAE,
    derived_decoder_widths,
)

SMALL = ModelConfig(encoder_widths=(2, 3, 4, 5), decoder_widths=(6, 5, 4, 3), latent_channels=3)


def test_paper_widths_are_the_default_and_pair_up():
    cfg = ModelConfig()
    assert cfg.encoder_widths == PAPER_ENCODER_WIDTHS == (32, 64, 128, 256)
    assert cfg.decoder_widths == PAPER_DECODER_WIDTHS == (512, 256, 128, 64)
    assert derived_decoder_widths(PAPER_ENCODER_WIDTHS) == PAPER_DECODER_WIDTHS
    assert cfg.latent_channels == 16


@pytest.mark.parametrize("res", [32, 16, 8, 4])
def test_every_stage_maps_blocks_to_a_4cubed_latent_and_back(res):
    model = PyramidVAE(SMALL)
    x = torch.randn(2, 4, res, res, res)
    mean, logvar = model.encode(x, res)
    assert mean.shape == logvar.shape == (2, 3, 4, 4, 4)
    pred = model.decode(mean, res)
    assert pred.shape == (2, 6, res, res, res)


def test_intermediate_shapes_follow_the_tables():
    """Encoder E1..E4 halve the side down to 4^3 with the widths of table 7; decoder D4..D1
    double it from 4^3 with the widths of table 8."""
    model = PyramidVAE(SMALL)
    h = model.encoder.inputs["32"](torch.zeros(1, 4, 32, 32, 32))
    sides = []
    for stage in model.encoder.stages:
        h = stage(h)
        sides.append((h.shape[1], h.shape[2]))
    assert sides == [(3, 16), (4, 8), (5, 4), (5, 4)]
    h = model.decoder.middle(model.decoder.latent_in(torch.zeros(1, 3, 4, 4, 4)))
    sides = []
    for stage in model.decoder.stages:
        h = stage(h)
        sides.append((h.shape[1], h.shape[2]))
    assert sides == [(6, 4), (5, 8), (4, 16), (3, 32)]


def test_the_paper_size_model_has_the_paper_shape():
    model = PyramidVAE(ModelConfig())
    assert model.encoder.inputs["16"].out_channels == 64
    assert model.encoder.posterior[-1].out_channels == 32
    assert model.decoder.latent_in.out_channels == 512
    assert model.decoder.heads["32"][-1].in_channels == 64
    assert all(h[-1].out_channels == 6 for h in model.decoder.heads.values())
