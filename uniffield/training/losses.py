"""Plain per-sample losses of the three outputs (the uncertainty method turns them into the
training loss with the predicted log-variances)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def rgb_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Per-ray L1 colour loss, ``(R, 3)`` x ``(R, 3)`` -> ``(R, 1)``."""
    return (pred - target).abs().mean(dim=-1, keepdim=True)


def feature_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Per-ray cosine distance ``1 - cos(pred, target)``, ``(R, D)`` -> ``(R, 1)``.

    Rays whose target is the zero vector (unlabelled pixels) get a loss of 0.
    """
    valid = target.norm(dim=-1, keepdim=True) > 1e-6
    cos = F.cosine_similarity(pred, target, dim=-1, eps=1e-6).unsqueeze(-1)
    return torch.where(valid, 1.0 - cos, torch.zeros_like(cos))


def tsdf_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Per-sample L1 TSDF loss (both in units of the truncation distance), ``(..., 1)``."""
    return (pred - target).abs()
