"""The objective of paper appendix D: L = 1.0 L_xyz + 0.01 L_empty + 0.5 L_sign + 1e-4 L_KL.

Input: the target block tensor ``[N, 4, R, R, R]`` (offsets in voxel units, sign in {-1, 0, +1},
0 = empty voxel), the prediction ``[N, 6, R, R, R]`` (offsets, logits of the sign classes
-1, 0, +1) and the posterior ``mean``, ``logvar``. Each term is a mean, so that its weight does not
depend on R or the batch size:

- ``L_xyz``: L1 distance of predicted to target offsets, mean over the 3 channels of the occupied
  voxels (0 when a batch has none);
- ``L_empty``: L1 norm of the predicted offsets, mean over the 3 channels of the empty voxels
  (the paper: "penalizes non-zero coordinate predictions in empty voxels");
- ``L_sign``: cross-entropy over the classes (-1, 0, +1) with class weights (1, 0.25, 1),
  normalized by the summed weights (PyTorch's weighted mean);
- ``L_KL``: KL divergence of N(mean, exp(logvar)) from N(0, 1), mean over latent elements.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

#: Paper appendix D / table 9.
LAMBDA_XYZ = 1.0
LAMBDA_EMPTY = 0.01
LAMBDA_SIGN = 0.5
LAMBDA_KL = 1e-4
SIGN_CLASS_WEIGHTS = (1.0, 0.25, 1.0)


@dataclass
class LossWeights:
    """Weights of the four terms and of the sign classes."""

    xyz: float = LAMBDA_XYZ
    empty: float = LAMBDA_EMPTY
    sign: float = LAMBDA_SIGN
    kl: float = LAMBDA_KL
    sign_classes: tuple[float, float, float] = SIGN_CLASS_WEIGHTS


def xyz_loss(pred_offsets: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean L1 offset error over the occupied voxels' 3 channels (0 if none is occupied)."""
    occupied = (target[:, 3] != 0).unsqueeze(1).expand_as(pred_offsets)
    if not occupied.any():
        return pred_offsets.sum() * 0.0
    return (pred_offsets - target[:, :3]).abs()[occupied].mean()


def empty_loss(pred_offsets: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean |offset| over the empty voxels' 3 channels (0 if none is empty)."""
    empty = (target[:, 3] == 0).unsqueeze(1).expand_as(pred_offsets)
    if not empty.any():
        return pred_offsets.sum() * 0.0
    return pred_offsets.abs()[empty].mean()


def sign_classes(target: torch.Tensor) -> torch.Tensor:
    """The class index of each voxel: 0 for sign -1, 1 for empty, 2 for sign +1."""
    return (target[:, 3].round().long() + 1).clamp(0, 2)


def sign_loss(logits: torch.Tensor, target: torch.Tensor, class_weights=SIGN_CLASS_WEIGHTS) -> torch.Tensor:
    """Weighted 3-class cross-entropy of the sign logits ``[N, 3, R, R, R]``."""
    w = torch.as_tensor(class_weights, dtype=logits.dtype, device=logits.device)
    return F.cross_entropy(logits, sign_classes(target), weight=w)


def kl_loss(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, exp(logvar)) || N(0, 1)), mean over all latent elements."""
    return 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).mean()


def vae_loss(pred, target, mean, logvar, weights: LossWeights = LossWeights()):
    """Total loss and a dict of its terms (detached floats)."""
    terms = {
        "xyz": xyz_loss(pred[:, :3], target),
        "empty": empty_loss(pred[:, :3], target),
        "sign": sign_loss(pred[:, 3:6], target, weights.sign_classes),
        "kl": kl_loss(mean, logvar),
    }
    total = (
        weights.xyz * terms["xyz"]
        + weights.empty * terms["empty"]
        + weights.sign * terms["sign"]
        + weights.kl * terms["kl"]
    )
    return total, {"loss": float(total.detach()), **{k: float(v.detach()) for k, v in terms.items()}}


@torch.no_grad()
def block_metrics(pred: torch.Tensor, target: torch.Tensor) -> dict:
    """Validation metrics: occupancy IoU, sign accuracy on occupied voxels, offset error there."""
    cls_pred = pred[:, 3:6].argmax(dim=1)
    cls_true = sign_classes(target)
    occ_pred, occ_true = cls_pred != 1, cls_true != 1
    inter = (occ_pred & occ_true).sum().item()
    union = (occ_pred | occ_true).sum().item()
    n_true = occ_true.sum().item()
    err = (pred[:, :3] - target[:, :3]).abs().mean(dim=1)[occ_true]
    return {
        "occupancy_iou": inter / union if union else 1.0,
        "sign_accuracy": (cls_pred == cls_true)[occ_true].float().mean().item() if n_true else 1.0,
        "offset_l1": err.mean().item() if n_true else 0.0,
        "predicted_per_true": occ_pred.sum().item() / n_true if n_true else 0.0,
    }
