"""Class-aware Hungarian assignment of decoder queries to target boxes (TransFusion style).

``cost[q, g] = w_cls * focal_cost(q, label_g) + w_center * L1(centre_q, centre_g) / extent
+ w_size * (1 - size_iou(q, g))``, and ``FORBIDDEN`` where the query's class (its heatmap peak class)
differs from the target's, where the centres are farther apart than ``max_center_distance`` metres or
where ``size_iou`` is below ``min_size_iou``. ``size_iou`` is the IoU of the two boxes' dimensions
placed at a common centre with a common heading (``Π min(d_q, d_g) / (V_q + V_g - Π min)``): a
yaw-free, position-free size agreement. Pairs left at ``FORBIDDEN`` after the assignment are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from labelfactory.models.losses import focal_class_cost

#: Cost of a forbidden pair; large enough to dominate any sum of allowed costs.
FORBIDDEN = 1.0e6


@dataclass(frozen=True)
class MatchWeights:
    """Weights and gates of the assignment cost."""

    cls: float = 0.15
    center: float = 0.25
    size: float = 0.25
    max_center_distance: float | None = None
    min_size_iou: float = 0.0


def size_iou(sizes_a: np.ndarray, sizes_b: np.ndarray) -> np.ndarray:
    """IoU of box dimensions at a common centre and heading: (Q, 3), (G, 3) metres -> (Q, G)."""
    a = np.asarray(sizes_a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(sizes_b, dtype=np.float64).reshape(-1, 3)
    inter = np.prod(np.minimum(a[:, None, :], b[None, :, :]), axis=-1)
    union = np.prod(a, axis=1)[:, None] + np.prod(b, axis=1)[None, :] - inter
    return inter / np.maximum(union, 1e-12)


def _host(values: torch.Tensor | np.ndarray, dtype) -> np.ndarray:
    """A host array of ``values`` (a tensor is detached and copied off its device)."""
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    return np.asarray(values, dtype=dtype)


def matching_cost(
    pred_logits: torch.Tensor,
    pred_boxes: torch.Tensor | np.ndarray,
    query_labels: torch.Tensor | np.ndarray,
    gt_boxes: np.ndarray,
    gt_labels: np.ndarray,
    extent: tuple[float, float],
    weights: MatchWeights = MatchWeights(),
) -> np.ndarray:
    """Assignment cost (Q, G) float64.

    ``pred_logits`` (Q, C) class logits; ``pred_boxes`` (Q, 7) decoded boxes; ``query_labels`` (Q,) the
    class each query stands for; ``gt_boxes`` (G, 7), ``gt_labels`` (G,); ``extent`` (x, y) metres of the
    BEV range used to normalise centre distances. The solver runs on the host: tensors are read
    there (detached) and the cost is a host array.
    """
    q_lab = _host(query_labels, np.int64).reshape(-1)
    g_lab = np.asarray(gt_labels, dtype=np.int64).reshape(-1)
    pb = _host(pred_boxes, np.float64).reshape(-1, 7)
    gb = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 7)
    if q_lab.shape[0] == 0 or g_lab.shape[0] == 0:
        return np.zeros((q_lab.shape[0], g_lab.shape[0]))
    cls_cost = focal_class_cost(pred_logits.detach().double()).cpu().numpy()[:, g_lab]  # (Q, G)
    delta = np.abs(pb[:, None, :2] - gb[None, :, :2])
    center_cost = (delta / np.asarray(extent, dtype=np.float64)).sum(-1)
    siou = size_iou(pb[:, 3:6], gb[:, 3:6])
    cost = weights.cls * cls_cost + weights.center * center_cost + weights.size * (1.0 - siou)
    forbidden = q_lab[:, None] != g_lab[None, :]
    if weights.max_center_distance is not None:
        forbidden |= np.hypot(delta[..., 0], delta[..., 1]) > weights.max_center_distance
    if weights.min_size_iou > 0:
        forbidden |= siou < weights.min_size_iou
    return np.where(forbidden, FORBIDDEN, cost)


def hungarian_assign(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost one-to-one assignment; returns (query indices, target indices) of allowed pairs.

    Pairs the solver could only fill with ``FORBIDDEN`` are dropped, so a target without an allowed
    query stays unmatched (and the query counts as background).
    """
    cost = np.asarray(cost, dtype=np.float64)
    if cost.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] < FORBIDDEN
    return rows[ok].astype(np.int64), cols[ok].astype(np.int64)
