"""LiDAR points around each local query box, in that box's own normalised frame, and their encoder.

The teacher's local stream corrects a GBS box. What it must see for that is *where the evidence is
relative to the box*, in a form that does not depend on what class the box is: the points of a
window around the box, expressed in the box frame (x along the box heading, y to its left, z up,
origin at the box centre) and divided by the box half extents, so that ``|u| <= 1`` is inside the
box along x whatever its size. A correction predicted from such coordinates (in box-relative units,
see :mod:`labelfactory.models.teacher`) is the same function for a 4.6 m car and an 11 m bus.

The window around a box with half extents ``e`` is ``max(window_scale * e, e + window_margin)`` per
axis: GBS centres are off by a fraction of the size for large objects and by more than the size
for small ones (a 0.4 m cone 0.24 m off). Up to ``k`` points per box are kept, chosen by a fixed
pseudo-random priority of each point (deterministic, and the same points for the same frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

#: Per-point input features: normalised box-frame coordinates (u, v, t), intensity, and the
#: distance outside the box footprint in the normalised frame (0 inside).
POINT_FEATURES = 5


@dataclass
class BoxPoints:
    """``features`` (M, k, POINT_FEATURES) and ``valid`` (M, k) bool of the points around M boxes."""

    features: torch.Tensor
    valid: torch.Tensor

    def counts(self) -> torch.Tensor:
        """Points per box, (M,) int64."""
        return self.valid.sum(dim=1)


def window_half_extents(boxes: torch.Tensor, scale: float, margin: float) -> torch.Tensor:
    """Half extents (M, 3) metres of the point window of ``boxes`` (M, 7)."""
    half = boxes[:, 3:6] / 2
    return torch.maximum(half * scale, half + margin)


def to_box_frame(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Coordinates (M, P, 3) metres of ``points`` (P, >=3) in the frame of each of ``boxes`` (M, 7):
    the torch twin of :func:`labelfactory.geometry.boxes.points_to_box_local` (the model runs it on
    batched tensors; a test pins that both agree)."""
    d = points[None, :, :3] - boxes[:, None, :3]
    c, s = torch.cos(boxes[:, 6])[:, None], torch.sin(boxes[:, 6])[:, None]
    return torch.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c, d[..., 2]], dim=-1)


def point_priority(n: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """A fixed pseudo-random priority (n,) float64 of a frame's points (Knuth's multiplicative hash of
    the index: distinct values, the same for the same frame whatever batch it is in)."""
    return torch.remainder(torch.arange(n, dtype=torch.int64, device=device) * 2654435761, 2**32).to(torch.float64)


@torch.no_grad()
def gather_box_points(
    points: torch.Tensor,
    point_batch: torch.Tensor,
    boxes: torch.Tensor,
    batch_index: torch.Tensor,
    k: int,
    scale: float = 1.5,
    margin: float = 1.0,
    num_frames: int | None = None,
) -> BoxPoints:
    """Points around each box in its normalised frame.

    ``points`` (P, 4) lidar frame ``(x, y, z, intensity in [0, 1])`` of all frames of a batch,
    ``point_batch`` (P,) their frame; ``boxes`` (M, 7) in the box convention and ``batch_index`` (M,)
    their frame. Returns :class:`BoxPoints` with at most ``k`` points per box (features: ``u, v, t``
    = box-frame coordinates over the half extents, intensity, and ``max(|u|-1, |v|-1, 0)``).
    ``num_frames``: the batch's frame count (None: read the frames of ``batch_index`` off the device).
    """
    m = boxes.shape[0]
    features = points.new_zeros(m, k, POINT_FEATURES)
    valid = torch.zeros(m, k, dtype=torch.bool, device=points.device)
    if m == 0 or k == 0 or points.shape[0] == 0:
        return BoxPoints(features, valid)
    b = boxes.to(points.dtype)
    half = b[:, 3:6] / 2
    window = window_half_extents(b, scale, margin)
    frames = torch.unique(batch_index).tolist() if num_frames is None else range(num_frames)
    for f in frames:
        rows = torch.nonzero(batch_index == f).squeeze(1)
        idx = torch.nonzero(point_batch == f).squeeze(1)
        if idx.numel() == 0 or rows.numel() == 0:
            continue
        local = to_box_frame(points[idx], b[rows])  # (Mf, Pf, 3)
        inside = (local.abs() <= window[rows, None, :]).all(dim=-1)
        score = torch.where(inside, point_priority(idx.numel(), points.device)[None, :],
                            torch.tensor(-1.0, dtype=torch.float64, device=points.device))
        top, pos = torch.topk(score, min(k, idx.numel()), dim=1)
        keep = top >= 0
        sel = torch.gather(local, 1, pos[..., None].expand(-1, -1, 3)) / half[rows, None, :]
        outside = (sel[..., :2].abs() - 1).amax(dim=-1).clamp(min=0)
        feats = torch.cat([sel, points[idx][pos][..., 3:4], outside[..., None]], dim=-1)
        n = pos.shape[1]
        features[rows, :n] = torch.where(keep[..., None], feats, torch.zeros_like(feats))
        valid[rows, :n] = keep
    return BoxPoints(features, valid)


class BoxPointEncoder(nn.Module):
    """PointNet over :class:`BoxPoints`: shared MLP, masked max-pool, plus the log point count.

    ``forward(box_points) -> (M, channels)``; boxes without points get a learned empty embedding.
    """

    def __init__(self, channels: int, hidden: int = 64):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(POINT_FEATURES, hidden // 2), nn.ReLU(inplace=True),
            nn.Linear(hidden // 2, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
        )
        self.out = nn.Sequential(nn.Linear(hidden + 1, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels))
        self.empty = nn.Parameter(torch.zeros(channels))

    def forward(self, bp: BoxPoints) -> torch.Tensor:
        h = self.mlp(bp.features)
        h = torch.where(bp.valid[..., None], h, torch.full_like(h, float("-inf"))).amax(dim=1)
        has = bp.valid.any(dim=1)
        h = torch.where(has[:, None], h, torch.zeros_like(h))
        count = torch.log1p(bp.counts().to(h.dtype))[:, None]
        return torch.where(has[:, None], self.out(torch.cat([h, count], dim=1)), self.empty.expand(h.shape[0], -1))
