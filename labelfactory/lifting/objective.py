"""The default GBS objective ``J`` of candidate boxes, batched over every object of a frame.

``J = w_iou * IoU + w_fit * sum_p w_p gain_p / (sum_p w_p + support_prior) - w_size * size``:
the IoU of the box's image rectangle with its object's 2D box(es) (mean over views), the
visibility gain of the object's support returns
(:func:`~labelfactory.lifting.scoring.visibility_gain`; ground returns, tested against the box
raised by ``clearance``, can only refute), and the squared log deviation of the size from the
prior. Candidates may belong to any object of any camera: one call scores a whole search round
of a frame.

The objects' returns are stored padded, as float32 coordinate planes ``(P, N)`` (points-major
structure of arrays: per-candidate constants broadcast along the contiguous axis). Candidates
are scored in chunks of at most ``PAIR_BUDGET`` candidate-return pairs, grouped by their
owner's return count with at most ``PADDING_BUDGET`` padded pairs per chunk.
:meth:`Objective.cheap` estimates ``J`` from subsampled returns and unclipped image
rectangles, for ranking exploratory moves.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from labelfactory.geometry.iou import rect_iou
from labelfactory.lifting.evidence import Evidence
from labelfactory.lifting.ground import GroundModel
from labelfactory.lifting.scoring import CameraStack, projected_rects_multi, visibility_gain_xyz
from labelfactory.lifting.search_params import SearchParams

#: candidate-return pairs per scoring chunk and candidate views per projection block: small
#: enough that the temporaries stay in cache (larger blocks are slower, not faster).
PAIR_BUDGET = 1 << 14
RECT_BUDGET = 1 << 11
#: a chunk is closed before it holds more padding than this (about one scoring call's overhead).
PADDING_BUDGET = 1 << 12


class PointSets:
    """Point sets, padded, points-major: ``x, y, z, length`` (P, N) float32 (column i: set i;
    ``length``: range from the lidar origin), ``weight`` (P, N) float32 (0 on padding),
    ``count`` (N,) int."""

    def __init__(self, points: list[np.ndarray], weights: list[np.ndarray]):
        n = len(points)
        self.count = np.array([p.shape[0] for p in points], dtype=np.int64)
        width = max(1, int(self.count.max()) if n else 1)
        flat = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in points] + [np.zeros((0, 3))])
        flat_w = np.concatenate([np.asarray(w, dtype=np.float64).reshape(-1) for w in weights] + [np.zeros(0)])
        col = np.repeat(np.arange(n), self.count)  # set of every point
        row = np.arange(col.size) - np.repeat(np.cumsum(self.count) - self.count, self.count)
        self.x, self.y, self.z, self.weight = (np.zeros((width, n), dtype=np.float32) for _ in range(4))
        for plane, values in zip((self.x, self.y, self.z, self.weight), (*flat.T, flat_w)):
            plane[row, col] = values
        self.length = np.sqrt(self.x ** 2 + self.y ** 2 + self.z ** 2)
        self._flat, self._flat_w, self._col, self._row = flat, flat_w, col, row

    def subset(self, limits: np.ndarray) -> "PointSets":
        """At most ``limits[i]`` rows of set i, evenly spaced (``np.linspace`` positions), their
        weights scaled so every set keeps its total weight (a cheap estimate of the same sums)."""
        limits = np.asarray(limits, dtype=np.int64)
        count, col, row = self.count, self._col, self._row
        keep = np.ones(col.size, dtype=bool)
        over = count[col] > limits[col]
        if over.any():
            # row r of a set of c > L rows is kept when it is floor(k (c - 1) / (L - 1)) for some k.
            c, lim = count[col[over]], limits[col[over]]
            k = np.ceil(row[over] * np.maximum(lim - 1, 1) / np.maximum(c - 1, 1) - 1e-9)
            hit = np.floor(k * (c - 1) / np.maximum(lim - 1, 1) + 1e-9) == row[over]
            keep[over] = hit & (lim > 0) & ((lim > 1) | (row[over] == 0))
        total = np.bincount(col, self._flat_w, minlength=count.size)
        kept = np.bincount(col[keep], self._flat_w[keep], minlength=count.size)
        scale = np.where(kept > 1e-12, total / np.maximum(kept, 1e-12), 1.0)
        points, weights, cols = self._flat[keep], (self._flat_w * scale[col])[keep], col[keep]
        bounds = np.searchsorted(cols, np.arange(count.size + 1))
        return PointSets([points[a:b] for a, b in zip(bounds[:-1], bounds[1:])],
                         [weights[a:b] for a, b in zip(bounds[:-1], bounds[1:])])

    def chunks(self, owner: np.ndarray) -> Iterator[tuple[np.ndarray, int]]:
        """Index chunks of the rows ``owner`` (sets), grouped by their point count: yields
        (indices, width), ``width`` the largest count of the chunk (rows of empty sets are
        skipped). Chunks hold at most ``PAIR_BUDGET`` padded pairs, and a chunk is closed
        before a larger count when its padding would exceed ``PADDING_BUDGET`` pairs (about the
        fixed cost of one more scoring call)."""
        counts = self.count[owner]
        order = np.argsort(counts, kind="stable")
        order = order[counts[order] > 0]
        if order.size == 0:
            return
        c = counts[order]
        cum = np.concatenate([[0], np.cumsum(c)])
        values, first = np.unique(c, return_index=True)
        bounds = [0]
        for g in range(1, values.size):
            start, stop = bounds[-1], (first[g + 1] if g + 1 < values.size else c.size)
            padding = (stop - start) * values[g] - (cum[stop] - cum[start])
            if padding > PADDING_BUDGET or (stop - start) * values[g] > PAIR_BUDGET:
                bounds.append(int(first[g]))
        bounds.append(c.size)
        for start, stop in zip(bounds[:-1], bounds[1:]):
            width = int(c[stop - 1])
            step = max(1, PAIR_BUDGET // width)
            for a in range(start, stop, step):
                yield order[a : min(a + step, stop)], int(c[min(a + step, stop) - 1])


class Objective:
    """Vectorised objective ``J`` (module docstring) of candidate boxes owned by ``evidences``."""

    def __init__(self, evidences: list[Evidence], ground: GroundModel, params: SearchParams):
        self.evs, self.ground, self.p = evidences, ground, params
        n = len(evidences)
        self.priors = np.stack([ev.prior for ev in evidences]).reshape(n, 3)
        # One padded store: object k's support returns are set k, its ground returns set N + k.
        sets = [ev.support for ev in evidences] + [ev.ground_pts for ev in evidences]
        weights = [ev.support_weight for ev in evidences] + [np.ones(ev.ground_pts.shape[0]) for ev in evidences]
        self.points = PointSets(sets, weights)
        # Cheap estimates of the point sums, to rank exploratory moves (see Objective.cheap).
        self.points_lite = self.points.subset(np.repeat([params.lite_points, params.lite_ground_points], n))
        self.norm = self.points.weight[:, :n].sum(axis=0, dtype=np.float64) + params.support_prior
        # Every object's views, flattened: object k owns views view_start[k] : view_start[k + 1].
        cameras: dict[str, int] = {}
        for ev in evidences:
            for v in ev.views:
                cameras.setdefault(v.camera.name, len(cameras))
        by_name = {v.camera.name: v.camera for ev in evidences for v in ev.views}
        self.camera_stack = CameraStack.of([by_name[name] for name in cameras])
        self.n_views = np.array([len(ev.views) for ev in evidences], dtype=np.int64)
        self.view_start = np.concatenate([[0], np.cumsum(self.n_views)])
        self.view_camera = np.array([cameras[v.camera.name] for ev in evidences for v in ev.views], dtype=np.int64)
        self.view_rect = np.array([v.rect for ev in evidences for v in ev.views], dtype=np.float64).reshape(-1, 4)

    def place(self, owner: np.ndarray, xy: np.ndarray, yaw: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
        """Boxes (M, 7) resting on the ground from BEV centres (M, 2), yaws (M,) and per-axis
        scales (M, 3) of their owner's prior (None: the prior)."""
        boxes = np.empty((xy.shape[0], 7))
        boxes[:, :2] = xy
        boxes[:, 3:6] = self.priors[owner] * (1.0 if scale is None else scale)
        boxes[:, 2] = self.ground.height_at(xy) + boxes[:, 5] / 2.0
        boxes[:, 6] = yaw
        return boxes

    def iou(self, owner: np.ndarray, boxes: np.ndarray, exact: bool = True) -> np.ndarray:
        """Projected IoU with the owner's 2D boxes, averaged over its views, (M,): every
        (candidate, view) pair of every camera in one projection call. ``exact=False``: boxes
        cut by the image border use their clipped corner rectangle (an upper bound of the true
        rectangle, cheaper)."""
        per = self.n_views[owner]
        if np.all(per == 1):
            cand, view = np.arange(boxes.shape[0]), self.view_start[owner]
        else:
            cand = np.repeat(np.arange(boxes.shape[0]), per)
            view = self.view_start[owner][cand] + np.arange(cand.size) - np.repeat(np.cumsum(per) - per, per)
        iou = np.empty(cand.size)
        for a in range(0, cand.size, RECT_BUDGET):  # cache-sized blocks
            c, v = cand[a : a + RECT_BUDGET], view[a : a + RECT_BUDGET]
            rects, valid = projected_rects_multi(boxes[c], self.camera_stack, self.view_camera[v], exact=exact)
            iou[a : a + RECT_BUDGET] = np.where(valid, rect_iou(rects, self.view_rect[v]), 0.0)
        return np.bincount(cand, iou, minlength=boxes.shape[0]) / per

    def gain(self, owner: np.ndarray, boxes: np.ndarray, surface: bool = False,
             lite: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Weighted visibility gain of the owners' returns (support + ground), (M,), and (when
        ``surface``) the number of support returns on each box's visible surface (M,).
        ``lite``: estimated from the subsampled point sets. Support and ground returns are scored
        in the same calls (ground: the box raised by ``clearance``, no occluder term, no surface
        band, refutation only)."""
        p = self.p
        m, n = boxes.shape[0], len(self.evs)
        raised = boxes.copy()
        raised[:, 2] += p.clearance / 2.0
        raised[:, 5] = np.maximum(raised[:, 5] - p.clearance, 0.05)
        rows_box = np.concatenate([boxes, raised])
        rows_set = np.concatenate([owner, owner + n])
        is_ground = np.r_[np.zeros(m, dtype=bool), np.ones(m, dtype=bool)]
        occluder = np.where(is_ground, 0.0, p.occluder_weight)
        band = np.where(is_ground, 0.0, p.surface_band)
        cap = np.where(is_ground, 0.0, np.inf).astype(np.float32)  # ground returns only refute
        pts = self.points_lite if lite else self.points
        gain = np.zeros(2 * m)
        n_surface = np.zeros(m, dtype=np.int64)
        for sel, width in pts.chunks(rows_set):
            o = rows_set[sel]
            x, y, z, length, w = (np.take(a[:width], o, axis=1) for a in (pts.x, pts.y, pts.z, pts.length, pts.weight))
            g = visibility_gain_xyz(x, y, z, rows_box[sel], p.surface_sigma, p.surface_offset, p.inside_floor,
                                    p.through_weight, occluder[sel], band[sel], ray_length=length)
            np.minimum(g, cap[sel], out=g)
            if surface:
                sup = ~is_ground[sel]
                n_surface[sel[sup]] = ((g[:, sup] > 0.0) & (w[:, sup] > 0.0)).sum(axis=0)
            gain[sel] = np.einsum("ij,ij->j", g, w)
        return gain[:m] + gain[m:], n_surface

    def size_penalty(self, owner: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """``sum(log(size / prior)^2)`` over l, w, h, (M,)."""
        return (np.log(boxes[:, 3:6] / self.priors[owner]) ** 2).sum(axis=1)

    def combine(self, owner: np.ndarray, boxes: np.ndarray, iou: np.ndarray, gain: np.ndarray) -> np.ndarray:
        """``J`` from its IoU and gain terms, (M,)."""
        p = self.p
        return (p.iou_weight * iou + p.fit_weight * gain / self.norm[owner]
                - p.size_weight * self.size_penalty(owner, boxes))

    def __call__(self, owner: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """``J`` of candidate boxes (M, 7) owned by objects ``owner`` (M,)."""
        return self.combine(owner, boxes, self.iou(owner, boxes), self.gain(owner, boxes)[0])

    def cheap(self, owner: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """An estimate of ``J`` at a fraction of the cost: the gain from at most ``lite_points``
        support and ``lite_ground_points`` ground returns per object (weights rescaled to the same
        totals) and the IoU of the clipped corner rectangle. Used to rank exploratory moves; every
        accepted move is scored with the exact ``J``."""
        return self.combine(owner, boxes, self.iou(owner, boxes, exact=False), self.gain(owner, boxes, lite=True)[0])
