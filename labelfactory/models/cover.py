"""Return cover: move a box so that it encloses the LiDAR returns at its faces (no class involved).

An annotated box encloses its object's returns; a GBS box often leaves some sticking out of a face,
because its visibility model expects returns a little *inside* the sensor-facing faces and the 2D
box fixes the rest only loosely. Two class-agnostic moves repair that, each in the box's own frame
(so they do not depend on where the box is, how it is turned, or what class it is):

* **shift**: the *body* returns are those :data:`GROUND_CLEARANCE` above the box bottom and at
  most :data:`MAX_ABOVE` above its top. Along each box axis (x along the heading, y to its left)
  with half extent ``e``, the object's returns reach from the box's own (those inside its
  footprint) outward in a chain: a body return within the box's extent across that axis and
  inside the window ``e + reach`` (``reach = cap + margin``) continues it when it lies at most
  :data:`CHAIN_GAP` beyond the chain so far. A chain ending at ``hi`` sticks out by ``out_hi =
  max(0, hi + margin - e)`` beyond the upper face, ``out_lo`` likewise beyond the lower one, and
  the box moves by ``clip(out_hi - out_lo, -cap, cap)``; its size never changes. The gap is what
  keeps neighbours out: objects stand apart (a row of barriers, a parked car behind another),
  while the returns along one surface are spaced by the scan pattern (0.2 deg of azimuth is
  0.24 m at 70 m). Chains sticking out on both sides cancel.
* **top**: the box top rises to the highest body return inside its footprint plus ``top_margin``
  (the bottom stays: GBS boxes rest on the ground); it is never lowered, since the sensor sees
  the top of tall objects only from afar.

A box with fewer than :data:`MIN_INSIDE` returns inside its footprint is left alone. Whether and
with what margin and cap each move is applied is *calibrated on seen classes*
(:func:`labelfactory.models.transfer.calibrate`), like the rest of what unseen classes get.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from labelfactory.models.box_points import to_box_frame

#: Returns lower than this above the box bottom are ground (metres), as in GBS's ground tolerance.
GROUND_CLEARANCE = 0.2
#: Returns higher than this above the box top are not its object (canopies, signs), metres.
MAX_ABOVE = 1.0
#: A box needs this many returns inside its footprint to be moved.
MIN_INSIDE = 3
#: A return further than this beyond the chain of its box's returns belongs to something else, metres
#: (on the points the teacher sees: cropped to its grid, thinned to ``max_points`` per frame).
CHAIN_GAP = 0.25
#: Boxes transformed at once (memory: ``BOX_CHUNK`` x points of a frame x 3 float64).
BOX_CHUNK = 16


@dataclass
class ReturnExtremes:
    """Where the returns around M boxes reach, in each box's frame (metres).

    ``reaches`` (R,) the window margins; ``lo``/``hi`` (M, R, 2) where the chains of body returns
    end along x and y in the window ``e + reach`` (module doc; ``+inf``/``-inf`` where the footprint
    has none); ``top`` (M,) the highest box-frame z (above the box centre) of the body returns inside
    the footprint (``-inf`` where none; at most :data:`MAX_ABOVE` above the top); ``inside`` (M,)
    int64 body returns inside the footprint.
    """

    reaches: tuple[float, ...]
    lo: np.ndarray
    hi: np.ndarray
    top: np.ndarray
    inside: np.ndarray

    @classmethod
    def no_returns(cls, m: int, reaches: Sequence[float]) -> "ReturnExtremes":
        """The extremes of ``m`` boxes without a single return around them."""
        r = len(reaches)
        return cls(tuple(float(v) for v in reaches), np.full((m, r, 2), np.inf), np.full((m, r, 2), -np.inf),
                   np.full(m, -np.inf), np.zeros(m, np.int64))

    @classmethod
    def concat(cls, parts: list["ReturnExtremes"], reaches: Sequence[float]) -> "ReturnExtremes":
        if not parts:
            return cls.no_returns(0, reaches)
        if any(not np.allclose(p.reaches, reaches) for p in parts):
            raise ValueError(f"extremes of other windows than {tuple(reaches)} cannot be concatenated")
        return cls(tuple(reaches), *(np.concatenate([getattr(p, f) for p in parts]) for f in ("lo", "hi", "top", "inside")))

    def reach_index(self, reach: float) -> int:
        hits = np.flatnonzero(np.isclose(self.reaches, reach))
        if hits.size == 0:
            raise ValueError(f"no extremes for reach {reach:g} m (have {self.reaches})")
        return int(hits[0])


def chain_end(values: torch.Tensor, start: torch.Tensor, gap: float = CHAIN_GAP) -> torch.Tensor:
    """Where a chain from ``start`` (M,) upward through ``values`` (M, P) (``-inf`` = absent) ends
    when consecutive links may be at most ``gap`` apart: (M,), ``start`` where nothing continues it."""
    v = torch.where(values > start[:, None], values, torch.inf).sort(dim=1).values
    steps = torch.diff(torch.cat([start[:, None], v], dim=1), dim=1)  # inf from the first absent value on
    links = torch.cumprod((steps <= gap).to(torch.int64), dim=1).sum(dim=1)  # how many values the chain takes
    ends = torch.cat([start[:, None], v], dim=1)
    return ends.gather(1, links[:, None]).squeeze(1)


@torch.no_grad()
def return_extremes(points: torch.Tensor, point_batch: torch.Tensor, boxes: torch.Tensor, batch_index: torch.Tensor,
                    reaches: Sequence[float]) -> ReturnExtremes:
    """:class:`ReturnExtremes` of ``boxes`` (M, 7) in frame ``batch_index`` (M,) among ``points`` (P, >=3)
    of frames ``point_batch`` (P,), for each window margin of ``reaches`` (metres)."""
    if points is None or point_batch is None:
        raise ValueError("the return cover needs the LiDAR points of the batch; build samples with "
                         "InputSpec.for_teacher(cfg) and teacher.local_points > 0")
    ext = ReturnExtremes.no_returns(boxes.shape[0], reaches)
    b = boxes.to(points.device, torch.float64)
    for f in torch.unique(batch_index).tolist():
        idx = torch.nonzero(point_batch == f).squeeze(1)
        if idx.numel() == 0:
            continue
        pts = points[idx, :3].to(torch.float64)
        rows = torch.nonzero(batch_index == f).squeeze(1)
        for chunk in torch.split(rows, BOX_CHUNK):
            _chunk_extremes(ext, pts, b, chunk, reaches)
    return ext


def _chunk_extremes(ext: ReturnExtremes, pts: torch.Tensor, b: torch.Tensor, rows: torch.Tensor,
                    reaches: Sequence[float]) -> None:
    """Fill ``ext`` at ``rows`` from one frame's points ``pts`` (P, 3) and the boxes ``b[rows]``."""
    lo, hi, top, inside = ext.lo, ext.hi, ext.top, ext.inside
    local = to_box_frame(pts, b[rows])  # (Mc, P, 3)
    h = b[rows, None, 3:6] / 2
    z = local[..., 2]
    body = (z > -h[..., 2] + GROUND_CLEARANCE) & (z <= h[..., 2] + MAX_ABOVE)  # (Mc, P)
    xy = local[..., :2].abs()
    near = body & (xy <= h[..., :2] + max(reaches, default=0.0)).all(dim=-1)
    cols = torch.nonzero(near.any(dim=0)).squeeze(1)  # the returns near any of these boxes
    if cols.numel() == 0:
        return
    local, xy, body, near = local[:, cols], xy[:, cols], body[:, cols], near[:, cols]
    z = local[..., 2]
    in_print = body & (xy <= h[..., :2]).all(dim=-1)
    at = rows.cpu().numpy()
    inside[at] = in_print.sum(dim=1).cpu().numpy()
    top[at] = torch.where(in_print, z, -torch.inf).amax(dim=1).cpu().numpy()
    for a in (0, 1):
        across = xy[..., 1 - a] <= h[..., 1 - a]  # beside the box across this axis: not its face's
        c = local[..., a]
        start_hi = torch.where(in_print, c, -torch.inf).amax(dim=1)
        start_lo = torch.where(in_print, c, torch.inf).amin(dim=1)
        for j, rj in enumerate(reaches):
            cand = near & across & (xy[..., a] <= h[..., a] + rj)
            hi[at, j, a] = chain_end(torch.where(cand, c, -torch.inf), start_hi).cpu().numpy()
            lo[at, j, a] = -chain_end(torch.where(cand, -c, -torch.inf), -start_lo).cpu().numpy()


def cover_returns(boxes: np.ndarray, extremes: ReturnExtremes, margin: float, cap: float,
                  top_margin: float | None) -> np.ndarray:
    """``boxes`` (M, 7) shifted (``cap > 0``) and raised (``top_margin`` not None) to cover their
    returns (module doc); ``extremes`` must hold the window ``reach = cap + margin`` when shifting."""
    out = np.array(boxes, dtype=np.float64, copy=True)
    if out.shape[0] == 0:
        return out
    half = out[:, 3:6] / 2
    ok = extremes.inside >= MIN_INSIDE
    if cap > 0:
        k = extremes.reach_index(cap + margin)
        lo, hi = extremes.lo[:, k], extremes.hi[:, k]
        with np.errstate(invalid="ignore"):
            out_hi = np.where(np.isfinite(hi), np.maximum(0.0, hi + margin - half[:, :2]), 0.0)
            out_lo = np.where(np.isfinite(lo), np.maximum(0.0, -half[:, :2] - (lo - margin)), 0.0)
        shift = np.where(ok[:, None], np.clip(out_hi - out_lo, -cap, cap), 0.0)
        c, s = np.cos(out[:, 6]), np.sin(out[:, 6])
        out[:, 0] += shift[:, 0] * c - shift[:, 1] * s
        out[:, 1] += shift[:, 0] * s + shift[:, 1] * c
    if top_margin is not None:
        rise = np.where(ok & np.isfinite(extremes.top), np.maximum(0.0, extremes.top + top_margin - half[:, 2]), 0.0)
        out[:, 5] += rise
        out[:, 2] += rise / 2
    return out
