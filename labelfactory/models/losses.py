"""Per-query losses: sigmoid focal classification and masked regression.

The dense heatmap loss lives in :mod:`labelfactory.models.heatmap`; these are the query-level losses
of the teacher's decoder (TransFusion style, ``docs/heads.md``) and the student's regression.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

FOCAL_ALPHA = 0.25
FOCAL_GAMMA = 2.0


def sigmoid_focal_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    weight: torch.Tensor | None = None,
    alpha: float = FOCAL_ALPHA,
    gamma: float = FOCAL_GAMMA,
) -> torch.Tensor:
    """Element-wise sigmoid focal loss (RetinaNet), summed. ``logits``/``targets`` (..., C), targets in {0, 1}.

    ``weight`` broadcasts against the loss (e.g. a (C,) per-class weight). The caller normalises
    (by the number of positives, as TransFusion does).
    """
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    loss = alpha_t * (1 - p_t).pow(gamma) * ce
    if weight is not None:
        loss = loss * weight
    return loss.sum()


def focal_class_cost(logits: torch.Tensor, alpha: float = FOCAL_ALPHA, gamma: float = FOCAL_GAMMA) -> torch.Tensor:
    """TransFusion's focal matching cost per class: ``pos - neg`` focal terms, (Q, C) -> (Q, C).

    ``cost[q, c]`` is low when query ``q`` is confident in class ``c``.
    """
    p = torch.sigmoid(logits)
    eps = 1e-12
    neg = (1 - alpha) * p.pow(gamma) * -torch.log(1 - p + eps)
    pos = alpha * (1 - p).pow(gamma) * -torch.log(p + eps)
    return pos - neg


def masked_l1(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, code_weight: torch.Tensor | None = None
) -> torch.Tensor:
    """``Σ mask * w * |pred - target|``, all (N, D) (``code_weight`` (D,)). Caller normalises."""
    err = (pred - target).abs() * mask
    if code_weight is not None:
        err = err * code_weight
    return err.sum()


def masked_smooth_l1(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, beta: float = 1.0 / 9.0, code_weight: torch.Tensor | None = None
) -> torch.Tensor:
    """``Σ mask * w * smooth_l1(pred - target)`` with transition ``beta``, all (N, D). Caller normalises."""
    err = F.smooth_l1_loss(pred, target, reduction="none", beta=beta) * mask
    if code_weight is not None:
        err = err * code_weight
    return err.sum()


class LossResult(NamedTuple):
    """A model's training loss: the ``total`` to back-propagate and its named ``parts`` (detached
    0-dim tensors, or host numbers such as match counts), for logging. Unpacks as ``total, parts``."""

    total: torch.Tensor
    parts: dict[str, torch.Tensor | float]
