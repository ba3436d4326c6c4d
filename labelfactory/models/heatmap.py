"""CenterPoint-style centre heatmaps: Gaussian targets, the modified focal loss and peak extraction.

Conventions follow OpenPCDet's ``CenterHead`` / ``centernet_utils`` (see
``docs/heads.md``), quirks included:

* the Gaussian radius is CenterNet's three-case formula with its non-standard divisions, fed the box
  length and width **in cells** regardless of yaw, and floored (``int``) before ``max(min_radius, .)``;
* the kernel has ``sigma = (2r + 1) / 6`` and is drawn by element-wise max at the **integer** cell of the
  centre, so the peak is exactly 1 there;
* the loss is CornerNet's focal loss (alpha 2, beta 4) on ``clamp(sigmoid(logit), 1e-4, 1 - 1e-4)``.

Regression targets are :mod:`labelfactory.models.box_coder`'s ``CENTER_CODE`` = ``(off_x, off_y, z,
log l, log w, log h, sin yaw, cos yaw[, vx, vy])`` where ``off`` is the centre's offset in cells from its integer cell (CenterPoint's order up to
velocity, which comes last here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from labelfactory.models.grid import BEVGrid

#: Velocity channels appended to :data:`~labelfactory.models.box_coder.CENTER_CODE` (m/s).
VELOCITY_CODE: tuple[str, ...] = ("vx", "vy")
#: Probability clamp of OpenPCDet's ``_sigmoid``.
PROB_EPS = 1e-4
#: Initial bias of heatmap / class-logit outputs: ``-log((1 - 0.1) / 0.1)``, a prior p of 0.1.
PRIOR_BIAS = -2.19


def gaussian_radius(height: np.ndarray | float, width: np.ndarray | float, min_overlap: float = 0.1) -> np.ndarray:
    """CenterNet's Gaussian radius (float, cells) for boxes of ``height`` x ``width`` cells.

    Implements the formula exactly as CenterPoint/OpenPCDet do, including the ``/2`` (instead of
    ``/2a``) in the second and third cases. Vectorised over numpy arrays.
    """
    h = np.asarray(height, dtype=np.float64)
    w = np.asarray(width, dtype=np.float64)
    o = float(min_overlap)
    b1 = h + w
    c1 = w * h * (1 - o) / (1 + o)
    r1 = (b1 + np.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - o) * w * h
    r2 = (b2 + np.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * o
    b3 = -2 * o * (h + w)
    c3 = (o - 1) * w * h
    r3 = (b3 + np.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return np.minimum(np.minimum(r1, r2), r3)


def heatmap_radius(
    length_cells: np.ndarray | float, width_cells: np.ndarray | float, min_overlap: float = 0.1, min_radius: int = 2
) -> np.ndarray:
    """Integer drawing radius: ``max(min_radius, int(gaussian_radius(l, w)))``, ``(N,)`` int64."""
    r = gaussian_radius(length_cells, width_cells, min_overlap)
    return np.maximum(np.asarray(r).astype(np.int64), int(min_radius))


def gaussian_kernel(radius: int) -> np.ndarray:
    """The ``(2r+1, 2r+1)`` float32 kernel ``exp(-(x²+y²)/(2σ²))``, ``σ = (2r+1)/6``, centre exactly 1."""
    diameter = 2 * int(radius) + 1
    sigma = diameter / 6.0
    m = (diameter - 1) / 2.0
    y, x = np.ogrid[-m : m + 1, -m : m + 1]
    kernel = np.exp(-(x * x + y * y) / (2 * sigma * sigma))
    kernel[kernel < np.finfo(kernel.dtype).eps * kernel.max()] = 0
    return kernel.astype(np.float32)


def draw_gaussian(heatmap: np.ndarray, center_int: tuple[int, int], radius: int) -> np.ndarray:
    """Max-splat a Gaussian of ``radius`` cells at integer cell ``(ix, iy)`` into ``heatmap`` (H, W).

    Modifies ``heatmap`` in place (and returns it); the kernel is cropped at the borders.
    """
    kernel = gaussian_kernel(radius)
    x, y = int(center_int[0]), int(center_int[1])
    height, width = heatmap.shape
    left, right = min(x, radius), min(width - x, radius + 1)
    top, bottom = min(y, radius), min(height - y, radius + 1)
    if left + right <= 0 or top + bottom <= 0:
        return heatmap
    window = heatmap[y - top : y + bottom, x - left : x + right]
    patch = kernel[radius - top : radius + bottom, radius - left : radius + right]
    np.maximum(window, patch, out=window)
    return heatmap


@dataclass
class CenterTargets:
    """Dense CenterPoint targets of one frame.

    ``heatmap`` (C, H, W) float32 in [0, 1]; ``ind`` (N,) int64 flat cell index ``iy*W + ix`` of every
    in-range box; ``labels`` (N,) class index; ``box_code`` (N, D) regression targets in
    :data:`~labelfactory.models.box_coder.CENTER_CODE` order (plus velocity when requested);
    ``code_mask`` (N, D) 1 where the target is
    known (velocity entries are 0 where the velocity is NaN); ``keep`` (N_in,) bool: which input boxes
    lie inside the grid and became targets.
    """

    heatmap: torch.Tensor
    ind: torch.Tensor
    labels: torch.Tensor
    box_code: torch.Tensor
    code_mask: torch.Tensor
    keep: np.ndarray

    def to(self, device: torch.device) -> "CenterTargets":
        """These targets with their tensors on ``device`` (built on the host, moved once)."""
        return CenterTargets(*(t.to(device) for t in (self.heatmap, self.ind, self.labels, self.box_code, self.code_mask)),
                             self.keep)


def build_center_targets(
    boxes: np.ndarray,
    labels: np.ndarray,
    grid: BEVGrid,
    num_classes: int,
    *,
    velocity: np.ndarray | None = None,
    with_velocity: bool = False,
    min_overlap: float = 0.1,
    min_radius: int = 2,
) -> CenterTargets:
    """CenterPoint targets for ``boxes`` (N, 7) with class indices ``labels`` (N,) on ``grid``.

    Boxes whose centre lies outside the grid's BEV range are not targets (the grid is the detection
    range); ``keep`` reports which were used. Non-finite boxes or non-positive sizes raise ValueError. ``velocity`` (N, 2)
    m/s is encoded when ``with_velocity``; NaN entries get ``code_mask`` 0.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    if labels.shape[0] != boxes.shape[0]:
        raise ValueError(f"{boxes.shape[0]} boxes but {labels.shape[0]} labels")
    if labels.size and (labels.min() < 0 or labels.max() >= num_classes):
        raise ValueError(f"class indices must lie in [0, {num_classes}), got {labels.min()}..{labels.max()}")
    if not np.all(np.isfinite(boxes)) or np.any(boxes[:, 3:6] <= 0):
        raise ValueError("boxes must be finite with positive l, w, h")
    H, W = grid.shape
    keep = grid.contains(boxes[:, :2])
    b, lab = boxes[keep], labels[keep]
    center = grid.world_to_cell(b[:, :2])
    center[:, 0] = np.clip(center[:, 0], 0, W - 0.5)
    center[:, 1] = np.clip(center[:, 1], 0, H - 0.5)
    center_int = center.astype(np.int64)
    radius = heatmap_radius(b[:, 3] / grid.cell, b[:, 4] / grid.cell, min_overlap, min_radius)
    heatmap = np.zeros((num_classes, H, W), dtype=np.float32)
    for k in range(b.shape[0]):
        draw_gaussian(heatmap[lab[k]], (center_int[k, 0], center_int[k, 1]), int(radius[k]))
    code = np.concatenate(
        [center - center_int, b[:, 2:3], np.log(b[:, 3:6]), np.sin(b[:, 6:7]), np.cos(b[:, 6:7])], axis=1
    )
    mask = np.ones_like(code)
    if with_velocity:
        vel = np.full((boxes.shape[0], 2), np.nan) if velocity is None else np.asarray(velocity, np.float64).reshape(-1, 2)
        vel = vel[keep]
        known = np.isfinite(vel)
        code = np.concatenate([code, np.where(known, vel, 0.0)], axis=1)
        mask = np.concatenate([mask, known.astype(np.float64)], axis=1)
    return CenterTargets(
        heatmap=torch.from_numpy(heatmap),
        ind=torch.from_numpy(center_int[:, 1] * W + center_int[:, 0]),
        labels=torch.from_numpy(lab),
        box_code=torch.from_numpy(code.astype(np.float32)),
        code_mask=torch.from_numpy(mask.astype(np.float32)),
        keep=keep,
    )


def clamped_sigmoid(logits: torch.Tensor) -> torch.Tensor:
    """``clamp(sigmoid(x), 1e-4, 1 - 1e-4)`` (OpenPCDet ``_sigmoid``)."""
    return torch.sigmoid(logits).clamp(PROB_EPS, 1 - PROB_EPS)


def heatmap_focal_loss(logits: torch.Tensor, target: torch.Tensor, class_weight: torch.Tensor | None = None) -> torch.Tensor:
    """CornerNet focal loss (alpha 2, beta 4) between ``logits`` and Gaussian ``target``, both (B, C, H, W).

    ``L = -[Σ_pos (1-p)² log p + Σ_neg (1-gt)⁴ p² log(1-p)] / max(N_pos, 1)`` with positives where
    ``target == 1``. ``class_weight`` (C,) scales every term of a class channel (e.g. 0.45 for unseen
    classes); ``N_pos`` counts positives of all classes unweighted.
    """
    p = clamped_sigmoid(logits)
    pos = target.eq(1).to(p.dtype)
    pos_term = torch.log(p) * (1 - p).pow(2) * pos
    neg_term = torch.log(1 - p) * p.pow(2) * (1 - target).pow(4) * (1 - pos)
    per_cell = pos_term + neg_term
    if class_weight is not None:
        per_cell = per_cell * class_weight.to(p.dtype).view(1, -1, 1, 1)
    return -per_cell.sum() / pos.sum().clamp(min=1.0)


@dataclass
class Peaks:
    """Top-K local maxima of a (B, C, H, W) heatmap: each field (B, K).

    ``scores`` the heatmap value, ``labels`` the class channel, ``iy``/``ix`` the integer cell.
    """

    scores: torch.Tensor
    labels: torch.Tensor
    iy: torch.Tensor
    ix: torch.Tensor

    def cell_centers(self) -> torch.Tensor:
        """Continuous cell coordinates of the peak cell centres, (B, K, 2) as ``(cx, cy)``."""
        return torch.stack([self.ix, self.iy], dim=-1).to(torch.float32) + 0.5


def flat_cell_index(iy: torch.Tensor, ix: torch.Tensor, width: int) -> torch.Tensor:
    """``iy * width + ix``, the flat cell index."""
    return iy * width + ix


def topk_peaks(probs: torch.Tensor, k: int, kernel: int = 3) -> Peaks:
    """Top-``k`` local maxima over all classes and cells of ``probs`` (B, C, H, W).

    A cell is a peak of its class channel when it equals the ``kernel`` x ``kernel`` max-pool around it
    (``kernel=1`` disables the suppression). ``k`` is capped at ``C*H*W``.
    """
    if kernel % 2 != 1:
        raise ValueError(f"peak kernel must be odd, got {kernel}")
    B, C, H, W = probs.shape
    if kernel > 1:
        pooled = F.max_pool2d(probs, kernel, stride=1, padding=kernel // 2)
        probs = probs * (probs == pooled).to(probs.dtype)
    k = min(int(k), C * H * W)
    scores, idx = probs.reshape(B, -1).topk(k, dim=1)
    labels = torch.div(idx, H * W, rounding_mode="floor")
    cell = idx % (H * W)
    return Peaks(scores=scores, labels=labels, iy=torch.div(cell, W, rounding_mode="floor"), ix=cell % W)


def gather_cells(feature: torch.Tensor, iy: torch.Tensor, ix: torch.Tensor) -> torch.Tensor:
    """Features at integer cells: ``feature`` (B, C, H, W), ``iy``/``ix`` (B, K) -> (B, K, C)."""
    B, C, H, W = feature.shape
    ind = flat_cell_index(iy, ix, W).unsqueeze(1).expand(B, C, -1)
    return feature.reshape(B, C, H * W).gather(2, ind).transpose(1, 2)
