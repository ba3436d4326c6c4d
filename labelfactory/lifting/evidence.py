"""The LiDAR evidence of 2D detections for the default GBS: frustum returns split into support and
ground sets, subsampled and clustered by depth, for all detections of a camera at once.

A return is *in* a detection when its pixel is in the 2D box (half-open, as in
:meth:`~labelfactory.lifting.frustum.CameraView.in_rect`) and its camera depth is at least
``min_depth``. Of those, returns ``ground_tolerance`` or more above the ground and at most
``prior height + max_height_above_prior`` above it are *support* (they may belong to the object),
returns below ``ground_tolerance`` are *ground* (they can only refute a box), the rest (canopies,
walls above) are ignored. A return inside k 2D boxes of its camera has support weight 1/k.

Both sets are thinned to the first return of every ``voxel``-metre cell (in the view's point
order), then to at most ``max_points`` / ``max_ground_points`` evenly spaced in that order. The
support is split into depth clusters where consecutive sorted camera depths differ by more than
``cluster_gap + cluster_gap_rel * depth``.

Everything is one batch per camera: the (detection, return) pairs come from a sort of the
returns by ``u`` and a binary search of every box's columns, so the cost grows with the number
of returns inside the boxes, not with (detections x returns).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from labelfactory.data.frame import Camera
from labelfactory.lifting.frustum import CameraView
from labelfactory.lifting.search_params import SearchParams


@dataclass
class View:
    """One (camera, 2D box) constraint of an object; ``rect`` (4,) pixels, clipped to the image."""

    camera: Camera
    rect: np.ndarray


@dataclass
class Evidence:
    """Everything the objective needs for one object.

    ``support`` (n, 3): non-ground in-frustum returns (the object's, and possibly occluders' or
    background's) with ``support_weight`` (n,); ``ground_pts`` (g, 3): in-frustum ground returns;
    ``clusters``: row indices into ``support`` of its depth clusters, largest first (ties: nearer
    first); ``prior`` (3,) the class size (l, w, h); ``support_rows`` (n,) and ``ground_rows``
    (g,): the returns' rows in the frame's point array (None: unknown), which identify a return
    seen by two cameras.
    """

    views: list[View]
    prior: np.ndarray
    support: np.ndarray
    support_weight: np.ndarray
    ground_pts: np.ndarray
    clusters: list[np.ndarray] = field(default_factory=list)
    support_rows: np.ndarray | None = None
    ground_rows: np.ndarray | None = None

    def merged(self, other: "Evidence") -> "Evidence":
        """Evidence of the same object seen in two cameras (views and points united - a return in
        both kept once, with the first evidence's weight; no clusters: a joint fit starts from the
        per-camera boxes)."""
        support, weight, sup_rows = _union(self.support, other.support, self.support_rows, other.support_rows,
                                           self.support_weight, other.support_weight)
        ground_pts, _, gnd_rows = _union(self.ground_pts, other.ground_pts, self.ground_rows, other.ground_rows,
                                         np.ones(self.ground_pts.shape[0]), np.ones(other.ground_pts.shape[0]))
        return Evidence(self.views + other.views, self.prior, support, weight, ground_pts,
                        support_rows=sup_rows, ground_rows=gnd_rows)


def _union(a: np.ndarray, b: np.ndarray, rows_a: np.ndarray | None, rows_b: np.ndarray | None,
           w_a: np.ndarray, w_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Points of ``a`` then those of ``b`` not in ``a`` (by frame row, else by coordinates), with
    their weights and rows."""
    if rows_a is not None and rows_b is not None:
        known = set(rows_a.tolist())
        new = np.fromiter((r not in known for r in rows_b.tolist()), dtype=bool, count=rows_b.size)
        rows = np.concatenate([rows_a, rows_b[new]])
    else:
        key_a = {tuple(p) for p in a.tolist()}
        new = np.array([tuple(p) not in key_a for p in b.tolist()], dtype=bool).reshape(-1)
        rows = None
    return (np.concatenate([a, b[new]]).reshape(-1, 3), np.concatenate([w_a, w_b[new]]), rows)


def rect_members(view: CameraView, rects: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (detection, return) pairs with the return's pixel in the detection's rect.

    ``rects`` (N, 4). Returns ``det`` (K,) and ``point`` (K,) (rows of ``view``), sorted by
    detection, then by point row.
    """
    u, v = view.uv[:, 0], view.uv[:, 1]
    order = np.argsort(u)
    us = u[order]
    lo = np.searchsorted(us, rects[:, 0], side="left")  # u >= x1
    hi = np.searchsorted(us, rects[:, 2], side="left")  # u < x2
    counts = np.maximum(hi - lo, 0)
    det = np.repeat(np.arange(rects.shape[0]), counts)
    starts = np.cumsum(counts) - counts
    point = order[np.arange(det.size) - np.repeat(starts - lo, counts)]
    keep = (v[point] >= rects[det, 1]) & (v[point] < rects[det, 3])
    det, point = det[keep], point[keep]
    rank = np.argsort(det * np.int64(u.size) + point)  # unique keys: any sort is exact
    return det[rank], point[rank]


def thin(xyz: np.ndarray, group: np.ndarray, voxel: float, limit: int) -> np.ndarray:
    """Row indices of a deterministic spatial subsample of points grouped by ``group``.

    ``xyz`` (K, 3), ``group`` (K,) sorted ascending (rows of a group in their preferred order).
    Per group: the first row of every ``voxel``-metre cell, then at most ``limit`` of those,
    evenly spaced (``np.linspace`` positions) in row order. Returns ascending row indices.
    """
    if xyz.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    cells = np.floor(xyz / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    n_groups = int(group.max()) + 1
    if float(n_groups) * float(np.prod(dims.astype(np.float64))) < 2.0 ** 62:
        key = ((group * dims[0] + cells[:, 0]) * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, first = np.unique(key, return_index=True)  # the first row of every (group, cell)
    else:  # huge extents: compare the columns
        keys = np.column_stack([group, cells])
        order = np.lexsort(keys.T[::-1])  # stable: within equal keys the first row comes first
        sk = keys[order]
        first = order[np.r_[True, np.any(sk[1:] != sk[:-1], axis=1)]]
    first = np.sort(first)
    g = group[first]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    counts = np.diff(np.r_[starts, g.size])
    over = counts > limit
    if not over.any():
        return first
    keep = np.ones(first.size, dtype=bool)
    for s, c in zip(starts[over], counts[over]):
        keep[s : s + c] = False
        keep[s + np.linspace(0, c - 1, limit).astype(np.int64)] = True
    return first[keep]


def depth_cluster_ids(depth: np.ndarray, group: np.ndarray, params: SearchParams) -> tuple[np.ndarray, np.ndarray]:
    """1D depth clusters within each group: ``depth`` (K,), ``group`` (K,) -> ``cluster`` (K,)
    ids (consecutive, nearest first within a group) and ``order`` (K,), the rows sorted by
    (group, depth). A cluster ends where consecutive sorted depths differ by more than
    ``cluster_gap + cluster_gap_rel * depth`` or the group changes."""
    order = np.lexsort((depth, group))
    if order.size == 0:
        return np.zeros(0, dtype=np.int64), order
    d, g = depth[order], group[order]
    cut = np.r_[True, (g[1:] != g[:-1]) | (np.diff(d) > params.cluster_gap + params.cluster_gap_rel * d[:-1])]
    return np.cumsum(cut) - 1, order


def gather_camera(view: CameraView, rects: np.ndarray, priors: np.ndarray, height: np.ndarray,
                  params: SearchParams) -> list[Evidence]:
    """Evidence of every detection of one camera. ``rects`` (N, 4) pixels, ``priors`` (N, 3)
    size priors (l, w, h) metres, ``height`` (Q,) height above ground of every return of ``view``.
    Returns N :class:`Evidence` (see the module docstring for the rules)."""
    n = rects.shape[0]
    det, point = rect_members(view, rects)
    share = np.bincount(point, minlength=view.uv.shape[0])
    hag = height[point]
    near_ok = view.depth[point] >= params.min_depth
    is_support = (hag >= params.ground_tolerance) & (hag <= priors[det, 2] + params.max_height_above_prior) & near_ok
    is_ground = (hag < params.ground_tolerance) & near_ok
    sup = np.flatnonzero(is_support)
    sup = sup[thin(view.xyz[point[sup]], det[sup], params.voxel, params.max_points)]
    gnd = np.flatnonzero(is_ground)
    gnd = gnd[thin(view.xyz[point[gnd]], det[gnd], params.voxel, params.max_ground_points)]
    sup_det, gnd_det = det[sup], det[gnd]
    sup_xyz = view.xyz[point[sup]]
    sup_w = 1.0 / np.maximum(share[point[sup]], 1)
    gnd_xyz = view.xyz[point[gnd]]
    sup_frame_rows, gnd_frame_rows = view.index[point[sup]], view.index[point[gnd]]
    # Depth clusters, as row indices local to each detection's support.
    cluster, order = depth_cluster_ids(view.depth[point[sup]], sup_det, params)
    sup_start = np.searchsorted(sup_det, np.arange(n + 1))
    gnd_start = np.searchsorted(gnd_det, np.arange(n + 1))
    local = order - sup_start[sup_det[order]]
    bounds = np.flatnonzero(np.r_[True, cluster[1:] != cluster[:-1], True]) if cluster.size else np.zeros(1, int)
    per_det: list[list[np.ndarray]] = [[] for _ in range(n)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        per_det[int(sup_det[order[a]])].append(local[a:b])
    out = []
    for k in range(n):
        s0, s1, g0, g1 = sup_start[k], sup_start[k + 1], gnd_start[k], gnd_start[k + 1]
        clusters = sorted(per_det[k], key=lambda c: -c.size)  # stable: nearer first among equals
        out.append(Evidence([View(view.camera, np.asarray(rects[k], dtype=np.float64))],
                            np.asarray(priors[k], dtype=np.float64), sup_xyz[s0:s1], sup_w[s0:s1],
                            gnd_xyz[g0:g1], clusters, sup_frame_rows[s0:s1], gnd_frame_rows[g0:g1]))
    return out
