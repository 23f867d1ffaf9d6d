"""Each loss term of appendix D on hand-made tensors."""

import math

import torch
import torch.nn.functional as F

from p2v_vae.losses import (
    LossWeights,
    block_metrics,
    empty_loss,
    kl_loss,
    sign_loss,
    vae_loss,
    xyz_loss,
)

#: The terms are means of a few float32 numbers.
TOL = 1e-6


def target_2cubed():
    """One 2^3 block: voxel (0,0,0) outside with offset (.25,.5,.75), voxel (1,1,1) inside with
    offset (.5,.5,.5), the other six empty."""
    t = torch.zeros(1, 4, 2, 2, 2)
    t[0, :, 0, 0, 0] = torch.tensor([0.25, 0.5, 0.75, 1.0])
    t[0, :, 1, 1, 1] = torch.tensor([0.5, 0.5, 0.5, -1.0])
    return t


def test_xyz_is_the_mean_l1_over_occupied_voxels_only():
    t = target_2cubed()
    p = torch.zeros(1, 3, 2, 2, 2)
    p[0, :, 0, 0, 0] = torch.tensor([0.25, 0.5, 1.0])  # error .25 in z
    p[0, :, 1, 0, 0] = 7.0  # empty voxel: no effect on L_xyz
    assert abs(xyz_loss(p, t).item() - (0.25 + 1.5) / 6) < TOL
    assert xyz_loss(p, torch.zeros(1, 4, 2, 2, 2)).item() == 0.0


def test_empty_penalizes_offsets_in_empty_voxels_only():
    t = target_2cubed()
    p = torch.zeros(1, 3, 2, 2, 2)
    p[0, :, 0, 0, 0] = 9.0  # occupied: no effect
    p[0, 0, 1, 0, 0] = -0.6
    assert abs(empty_loss(p, t).item() - 0.6 / 18) < TOL


def test_sign_is_weighted_cross_entropy_with_empty_class_down_weighted():
    t = target_2cubed()
    logits = torch.zeros(1, 3, 2, 2, 2)  # uniform: every voxel costs log 3
    assert abs(sign_loss(logits, t).item() - math.log(3)) < TOL
    logits[0, 2, 0, 0, 0] = 5.0  # the outside voxel right and confident
    ce = F.cross_entropy(logits, torch.tensor([[[[2, 1], [1, 1]], [[1, 1], [1, 0]]]]), reduction="none")
    w = torch.tensor([[[[1.0, 0.25], [0.25, 0.25]], [[0.25, 0.25], [0.25, 1.0]]]])
    assert abs(sign_loss(logits, t).item() - ((ce * w).sum() / w.sum()).item()) < TOL
    assert abs(w.sum().item() - 3.5) < TOL


def test_kl_is_zero_at_the_prior_and_matches_the_closed_form():
    assert kl_loss(torch.zeros(2, 4), torch.zeros(2, 4)).item() == 0.0
    mean, logvar = torch.tensor([1.0, 0.0]), torch.tensor([0.0, math.log(4.0)])
    want = 0.5 * ((1 + 1 - 1 - 0) + (0 + 4 - 1 - math.log(4))) / 2
    assert abs(kl_loss(mean, logvar).item() - want) < TOL


def test_total_uses_the_paper_weights():
    w = LossWeights()
    assert (w.xyz, w.empty, w.sign, w.kl, w.sign_classes) == (1.0, 0.01, 0.5, 1e-4, (1.0, 0.25, 1.0))
    t = target_2cubed()
    pred = torch.randn(1, 6, 2, 2, 2)
    mean, logvar = torch.randn(1, 2, 1, 1, 1), torch.randn(1, 2, 1, 1, 1)
    total, terms = vae_loss(pred, t, mean, logvar)
    want = terms["xyz"] + 0.01 * terms["empty"] + 0.5 * terms["sign"] + 1e-4 * terms["kl"]
    assert abs(total.item() - want) < TOL


def test_block_metrics_of_a_perfect_prediction():
    t = target_2cubed()
    pred = torch.zeros(1, 6, 2, 2, 2)
    pred[:, :3] = t[:, :3]
    cls = (t[:, 3].long() + 1)
    pred[:, 3:] = F.one_hot(cls, 3).permute(0, 4, 1, 2, 3).float() * 10
    m = block_metrics(pred, t)
    assert m["occupancy_iou"] == 1.0 and m["sign_accuracy"] == 1.0 and m["offset_l1"] == 0.0
