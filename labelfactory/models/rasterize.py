"""Rotated boxes onto the BEV grid, and max-pooling BEV features over each box's cells.

A cell belongs to a box when its **centre** lies inside the box footprint (closed edges, the test of
:func:`labelfactory.geometry.boxes.points_in_boxes` in BEV). The cell holding the box centre always
belongs to it, so boxes smaller than a cell still cover one cell. Work is done per box in the window
of cells around its circumscribed circle, vectorised over boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from labelfactory.models.grid import BEVGrid


@dataclass
class BoxCells:
    """Sparse box -> cell membership: parallel (M,) int64 tensors, grouped by ``box_index``."""

    box_index: torch.Tensor
    iy: torch.Tensor
    ix: torch.Tensor
    num_boxes: int

    def counts(self) -> torch.Tensor:
        """Cells per box, (num_boxes,) int64 (0 for boxes entirely outside the grid)."""
        ones = torch.ones_like(self.box_index)
        return torch.zeros(self.num_boxes, dtype=torch.int64, device=self.box_index.device).index_add_(0, self.box_index, ones)

    def dense(self, grid: BEVGrid) -> torch.Tensor:
        """Dense masks, (num_boxes, H, W) bool."""
        H, W = grid.shape
        mask = torch.zeros(self.num_boxes, H, W, dtype=torch.bool, device=self.ix.device)
        mask[self.box_index, self.iy, self.ix] = True
        return mask


def _as_boxes(boxes: torch.Tensor) -> torch.Tensor:
    b = torch.as_tensor(boxes, dtype=torch.float64)
    return (b[None] if b.ndim == 1 else b)[:, :7]


def _cell_windows(b: torch.Tensor, grid: BEVGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """The (N, 2) first and last cell (ix, iy) of each box's circumscribed-circle window, clamped to the grid."""
    H, W = grid.shape
    origin = b.new_tensor([grid.x_min, grid.y_min])
    half_diag = 0.5 * torch.hypot(b[:, 3], b[:, 4])
    lo = torch.floor((b[:, :2] - half_diag[:, None] - origin) / grid.cell).long()
    hi = torch.floor((b[:, :2] + half_diag[:, None] - origin) / grid.cell).long()
    lo[:, 0].clamp_(0, W - 1)
    lo[:, 1].clamp_(0, H - 1)
    hi[:, 0].clamp_(-1, W - 1)
    hi[:, 1].clamp_(-1, H - 1)
    return lo, hi


def window_span(boxes: torch.Tensor, grid: BEVGrid) -> int:
    """The widest cell window of ``boxes`` (a host read: call it on host boxes and pass it to
    :func:`box_cells` as ``span`` to keep the device pass free of it); 1 for no boxes."""
    b = _as_boxes(boxes)
    if b.shape[0] == 0:
        return 1
    lo, hi = _cell_windows(b, grid)
    return int((hi - lo + 1).clamp(min=1).max())


def box_cells(boxes: torch.Tensor, grid: BEVGrid, span: int | None = None) -> BoxCells:
    """Cells covered by each box of ``boxes`` (N, >=7) in the box convention (only x, y, l, w, yaw are used).

    ``span``: at least the widest window of the boxes (:func:`window_span`; read from ``boxes`` when
    None); a larger one gives the same cells."""
    b = _as_boxes(boxes)
    n = b.shape[0]
    empty = torch.zeros(0, dtype=torch.int64, device=b.device)
    if n == 0:
        return BoxCells(empty, empty, empty, 0)
    H, W = grid.shape
    cell = grid.cell
    origin = b.new_tensor([grid.x_min, grid.y_min])
    lo, hi = _cell_windows(b, grid)
    span = window_span(b, grid) if span is None else int(span)
    steps = torch.arange(span, device=b.device)
    ix = lo[:, 0:1] + steps  # (N, S)
    iy = lo[:, 1:2] + steps
    ix_ok = ix <= hi[:, 0:1]
    iy_ok = iy <= hi[:, 1:2]
    cx = origin[0] + (ix.double() + 0.5) * cell  # (N, S)
    cy = origin[1] + (iy.double() + 0.5) * cell
    dx = cx[:, None, :] - b[:, 0, None, None]  # (N, S_y, S_x)
    dy = cy[:, :, None] - b[:, 1, None, None]
    c, s = torch.cos(b[:, 6])[:, None, None], torch.sin(b[:, 6])[:, None, None]
    lx = dx * c + dy * s
    ly = -dx * s + dy * c
    inside = (lx.abs() <= b[:, 3, None, None] / 2) & (ly.abs() <= b[:, 4, None, None] / 2)
    inside &= iy_ok[:, :, None] & ix_ok[:, None, :]
    # The cell holding the centre always belongs to the box.
    ccell = torch.floor((b[:, :2] - origin) / cell).long()
    centre_in = (ccell[:, 0] >= 0) & (ccell[:, 0] < W) & (ccell[:, 1] >= 0) & (ccell[:, 1] < H)
    rows = torch.nonzero(centre_in).squeeze(1)
    inside[rows, ccell[rows, 1] - lo[rows, 1], ccell[rows, 0] - lo[rows, 0]] = True
    k, sy, sx = torch.nonzero(inside, as_tuple=True)
    return BoxCells(box_index=k, iy=iy[k, sy], ix=ix[k, sx], num_boxes=n)


def rasterize_boxes(boxes: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Dense BEV masks of ``boxes`` (N, 7): (N, H, W) bool."""
    return box_cells(torch.as_tensor(boxes), grid).dense(grid)


def box_max_pool(bev: torch.Tensor, cells: BoxCells, batch_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Max-pool ``bev`` (B, C, H, W) over each box's cells.

    ``batch_index`` (N,) gives each box's frame. Returns pooled features (N, C) (zeros for boxes with no
    cell in the grid) and ``has_cells`` (N,) bool. Differentiable w.r.t. ``bev``.
    """
    B, C, H, W = bev.shape
    n = cells.num_boxes
    flat = bev.permute(0, 2, 3, 1).reshape(B * H * W, C)
    rows = batch_index.to(torch.int64)[cells.box_index] * (H * W) + cells.iy * W + cells.ix
    feats = flat.index_select(0, rows)
    out = bev.new_zeros(n, C)
    out = out.scatter_reduce(0, cells.box_index[:, None].expand(-1, C), feats, reduce="amax", include_self=False)
    return out, cells.counts() > 0
