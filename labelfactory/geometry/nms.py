"""Greedy non-maximum suppression for rotated 3D boxes (BEV or 3D IoU) and image boxes.

Semantics (all functions): boxes are visited by descending score, ties broken by the lower input
index; a visited box that is still alive is kept and suppresses every later box whose IoU with it
is **strictly greater** than ``iou_threshold``. Results are indices into the input, in visiting
order (descending score). With ``labels``/``groups``, only boxes of the same label suppress each
other; the result is still one list in global score order.

Implementation: candidate pairs are found without an N² matrix by a sweep-and-prune over the
boxes' BEV bounding circles (image boxes: their x-intervals), then screened cheaply (same label,
an IoU upper bound from the sizes, separating axes). The greedy pass walks the candidates in
visiting order, in blocks, computing exact IoUs in one vectorised batch per block and only for
pairs whose boxes are both still alive, so a dense cluster of duplicates costs about
(kept boxes x neighbours) IoUs. When even the sweep finds more than ``PAIR_BUDGET`` pairs, it
falls back to the classic loop that screens each kept box against all later alive boxes.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from labelfactory.errors import ConfigError, DataError
from labelfactory.geometry.iou import (
    circles_meet,
    may_overlap,
    pair_iou,
    range_pairs,
    rect_iou,
    validate_boxes,
    validate_rects,
)

NMS_MODES = ("bev", "3d")
#: Candidate pairs above which NMS switches from the sparse-graph pass to the per-keep loop.
PAIR_BUDGET = 2_000_000
# Candidate pairs whose exact IoU is computed per batch of the greedy pass.
_BLOCK_PAIRS = 4096


# --------------------------------------------------------------------------- argument checks


def _check_threshold(iou_threshold: float) -> float:
    thr = float(iou_threshold)
    if not 0.0 <= thr <= 1.0:
        raise ConfigError(f"NMS IoU threshold must be in [0, 1], got {iou_threshold!r}", where="iou_threshold",
                          fix="set the NMS IoU threshold to a value in [0, 1] (e.g. 0.1 for BEV fusion)")
    return thr


def _check_cap(value: int | None, name: str) -> int | None:
    if value is None:
        return None
    if int(value) != value or value < 0:
        raise ConfigError(f"{name} must be a non-negative integer or None, got {value!r}", where=name,
                          fix=f"set {name} to a box count, or leave it unset for no limit")
    return int(value)


def _check_scores(scores: np.ndarray, n: int) -> np.ndarray:
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if s.shape[0] != n:
        raise DataError(f"got {s.shape[0]} scores for {n} boxes", where="scores", fix="pass one score per box")
    if not np.all(np.isfinite(s)):
        raise DataError("scores have NaN/inf values", where="scores", fix="drop boxes with non-finite scores first")
    return s


def _label_codes(labels: np.ndarray, n: int, name: str) -> np.ndarray:
    lab = np.asarray(labels)
    if lab.ndim != 1 or lab.shape[0] != n:
        raise DataError(f"got {lab.shape} {name} for {n} boxes", where=name,
                        fix=f"pass one {name[:-1]} per box (ints or class names)")
    return np.unique(lab, return_inverse=True)[1].reshape(-1)


def _visiting_order(scores: np.ndarray) -> np.ndarray:
    """Descending score, ties by lower index (a stable sort of the negated scores)."""
    return np.argsort(-scores, kind="stable")


# --------------------------------------------------------------------------- greedy core


def _screened_self_pairs(
    lo: np.ndarray, hi: np.ndarray, screen: Callable[[np.ndarray, np.ndarray], np.ndarray], budget: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """Candidate pairs ``(src, dst)``, ``src < dst`` (positions in visiting order), sorted by ``src``.

    Sort-and-sweep finds every pair whose closed intervals ``[lo, hi]`` overlap (O(N log N +
    pairs)); ``screen(i, j)`` then keeps the pairs that may suppress. Returns None when more
    than ``budget`` pairs overlap on the sweep axis.
    """
    n = lo.shape[0]
    by_lo = np.argsort(lo, kind="stable")
    first = np.arange(1, n + 1)
    end = np.searchsorted(lo[by_lo], hi[by_lo], side="right")
    if int(np.maximum(end - first, 0).sum()) > budget:
        return None
    src, dst = [np.zeros(0, dtype=np.int64)], [np.zeros(0, dtype=np.int64)]
    for rows, cols in range_pairs(first, end):
        i, j = by_lo[rows], by_lo[cols]
        i, j = np.minimum(i, j), np.maximum(i, j)
        ok = screen(i, j)
        src.append(i[ok])
        dst.append(j[ok])
    src, dst = np.concatenate(src), np.concatenate(dst)
    order = np.argsort(src, kind="stable")
    return src[order], dst[order]


def _greedy_blocked(
    n: int, src: np.ndarray, dst: np.ndarray, suppresses: Callable[[np.ndarray, np.ndarray], np.ndarray]
) -> np.ndarray:
    """Greedy NMS over candidate pairs ``src < dst`` sorted by ``src``; returns kept positions.

    Sources are taken in blocks of about ``_BLOCK_PAIRS`` pairs; ``suppresses(i, j)`` (exact
    IoU > threshold) is evaluated in one batch per block, only for pairs whose both ends are still
    alive, so crowded clusters cost about (kept boxes x neighbours) IoUs, not all pairs.
    """
    alive = np.ones(n, dtype=bool)
    indptr = np.searchsorted(src, np.arange(n + 1))
    start = 0
    while start < n:
        stop = max(start + 1, int(np.searchsorted(indptr, indptr[start] + _BLOCK_PAIRS, side="right")) - 1)
        s, d = src[indptr[start] : indptr[stop]], dst[indptr[start] : indptr[stop]]
        live = alive[s] & alive[d]
        s, d = s[live], d[live]
        if s.size:
            hit = suppresses(s, d)
            s, d = s[hit], d[hit]
            sources, at = np.unique(s, return_index=True)
            for u, lo, hi in zip(sources.tolist(), at.tolist(), [*at[1:].tolist(), s.size]):
                if alive[u]:
                    alive[d[lo:hi]] = False
        start = stop
    return np.flatnonzero(alive)


def _greedy(
    n: int,
    lo: np.ndarray,
    hi: np.ndarray,
    screen: Callable[[np.ndarray, np.ndarray], np.ndarray],
    suppresses: Callable[[np.ndarray, np.ndarray], np.ndarray],
    budget: int,
) -> np.ndarray:
    """Greedy NMS of ``n`` boxes in visiting order with sweep intervals ``[lo, hi]`` (n,);
    returns kept positions.

    ``screen(i, j)`` is the cheap may-suppress test, ``suppresses(i, j)`` the exact one (IoU >
    threshold). Candidate pairs come from the sweep (:func:`_screened_self_pairs`); when more
    than ``budget`` pairs overlap on the sweep axis, each kept box instead screens and tests all
    later alive boxes.
    """
    pairs = _screened_self_pairs(lo, hi, screen, budget)
    if pairs is not None:
        return _greedy_blocked(n, *pairs, suppresses)
    alive = np.ones(n, dtype=bool)
    for k in range(n - 1):
        if alive[k]:
            j = k + 1 + np.flatnonzero(alive[k + 1 :])
            i = np.full(j.size, k)
            j = j[screen(i, j)]
            alive[j[suppresses(i[: j.size], j)]] = False
    return np.flatnonzero(alive)


def _may_beat(size_i: np.ndarray, size_j: np.ndarray, inter_bound: np.ndarray, thr: float) -> np.ndarray:
    """False where IoU <= ``inter_bound / (size_i + size_j - inter_bound)`` cannot exceed ``thr``."""
    union = size_i + size_j - inter_bound
    bound = np.divide(inter_bound, union, out=np.zeros_like(union), where=union > 0)
    return bound >= thr - 1e-9


def _nms_rotated_sorted(b: np.ndarray, codes: np.ndarray | None, thr: float, mode: str, budget: int) -> np.ndarray:
    """Greedy NMS of boxes ``b`` (n, 7) already in visiting order; returns kept positions."""
    n = b.shape[0]
    if n <= 1:
        return np.arange(n)
    use_z = mode == "3d"
    area = b[:, 3] * b[:, 4]
    size = area * b[:, 5] if use_z else area

    radius = 0.5 * np.hypot(b[:, 3], b[:, 4])
    x, y = b[:, 0], b[:, 1]
    bottom, top = b[:, 2] - 0.5 * b[:, 5], b[:, 2] + 0.5 * b[:, 5]

    def screen(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Cheap tests on 1D columns: same label, footprint circles meet, the IoU bound."""
        ok = circles_meet(x, y, radius, i, x, y, radius, j)
        if codes is not None:
            ok &= codes[i] == codes[j]
        inter_bound = np.minimum(area[i], area[j])
        if use_z:
            inter_bound = inter_bound * np.maximum(np.minimum(top[i], top[j]) - np.maximum(bottom[i], bottom[j]), 0.0)
        return ok & _may_beat(size[i], size[j], inter_bound, thr)

    def suppresses(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Separating axes, then the exact IoU, for the pairs still alive."""
        hit = may_overlap(b[i], b[j], use_z)
        k = np.flatnonzero(hit)
        hit[k] = pair_iou(b[i[k]], b[j[k]], mode) > thr
        return hit

    axis = 0 if np.ptp(b[:, 0]) >= np.ptp(b[:, 1]) else 1
    return _greedy(n, b[:, axis] - radius, b[:, axis] + radius, screen, suppresses, budget)


def _rank_within_label(codes: np.ndarray) -> np.ndarray:
    """0-based rank of each position among earlier positions with the same code."""
    order = np.argsort(codes, kind="stable")
    sorted_codes = codes[order]
    starts = np.flatnonzero(np.r_[True, sorted_codes[1:] != sorted_codes[:-1]])
    group_start = np.repeat(starts, np.diff(np.r_[starts, codes.size]))
    rank = np.empty(codes.size, dtype=np.int64)
    rank[order] = np.arange(codes.size) - group_start
    return rank


def _within_cap(codes: np.ndarray | None, n: int, cap: int | None) -> np.ndarray:
    """Mask of the first ``cap`` of ``n`` entries in visiting order, per label when ``codes`` (n,)
    is given; all entries when ``cap`` is None."""
    if cap is None:
        return np.ones(n, dtype=bool)
    if codes is None:
        return np.arange(n) < cap
    return _rank_within_label(codes) < cap


def _run_rotated(boxes, scores, labels, iou_threshold, mode, pre_max, post_max, budget) -> np.ndarray:
    if mode not in NMS_MODES:
        raise ConfigError(f"unknown NMS mode {mode!r}", where="mode", fix=f"use one of {NMS_MODES}")
    thr = _check_threshold(iou_threshold)
    pre_max, post_max = _check_cap(pre_max, "pre_max"), _check_cap(post_max, "post_max")
    b = validate_boxes(boxes, "boxes")
    s = _check_scores(scores, b.shape[0])
    codes = None if labels is None else _label_codes(labels, b.shape[0], "labels")
    order = _visiting_order(s)
    order = order[_within_cap(None if codes is None else codes[order], order.size, pre_max)]
    kept = order[_nms_rotated_sorted(b[order], None if codes is None else codes[order], thr, mode, budget)]
    return kept[_within_cap(None if codes is None else codes[kept], kept.size, post_max)]


def nms_bev(
    boxes: np.ndarray,
    scores: np.ndarray,
    iou_threshold: float,
    mode: str = "bev",
    pre_max: int | None = None,
    post_max: int | None = None,
) -> np.ndarray:
    """Class-agnostic greedy NMS of rotated 3D boxes.

    ``boxes`` (N, 7) in the box convention, ``scores`` (N,); ``mode="bev"`` uses rotated BEV IoU,
    ``"3d"`` 3D IoU (exact, see :mod:`labelfactory.geometry.iou`). ``pre_max`` keeps only the
    best-scored boxes before suppression, ``post_max`` truncates the result (OpenPCDet
    ``NMS_PRE_MAXSIZE`` / ``NMS_POST_MAXSIZE``). Returns kept indices into ``boxes``, (K,) int64,
    by descending score (ties: lower index first).
    """
    return _run_rotated(boxes, scores, None, iou_threshold, mode, pre_max, post_max, PAIR_BUDGET)


def class_aware_nms(
    boxes: np.ndarray,
    scores: np.ndarray,
    labels: np.ndarray,
    iou_threshold: float,
    mode: str = "bev",
    pre_max: int | None = None,
    post_max: int | None = None,
) -> np.ndarray:
    """Greedy NMS of rotated 3D boxes within each label. ``labels`` (N,) ints or class names.

    Boxes of different labels never suppress each other; ``pre_max``/``post_max`` apply per label.
    Returns kept indices (K,) int64 in global descending-score order (ties: lower index first).
    """
    return _run_rotated(boxes, scores, labels, iou_threshold, mode, pre_max, post_max, PAIR_BUDGET)


# --------------------------------------------------------------------------- image boxes


def _nms_rects_sorted(r: np.ndarray, codes: np.ndarray | None, thr: float, budget: int) -> np.ndarray:
    """Greedy NMS of image boxes ``r`` (n, 4) already in visiting order; returns kept positions."""
    n = r.shape[0]
    if n <= 1:
        return np.arange(n)
    area = (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])

    def screen(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        ok = (area[i] > 0) & (area[j] > 0) & (r[i, 1] <= r[j, 3]) & (r[j, 1] <= r[i, 3])
        ok &= _may_beat(area[i], area[j], np.minimum(area[i], area[j]), thr)
        if codes is not None:
            ok &= codes[i] == codes[j]
        return ok

    def suppresses(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        return rect_iou(r[i], r[j]) > thr

    return _greedy(n, r[:, 0], r[:, 2], screen, suppresses, budget)


def _run_rects(boxes, scores, groups, iou_threshold, budget) -> np.ndarray:
    thr = _check_threshold(iou_threshold)
    r = validate_rects(boxes, "boxes")
    s = _check_scores(scores, r.shape[0])
    codes = None if groups is None else _label_codes(groups, r.shape[0], "groups")
    order = _visiting_order(s)
    return order[_nms_rects_sorted(r[order], None if codes is None else codes[order], thr, budget)]


def nms_2d(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS of image boxes ``(x1, y1, x2, y2)`` pixels, (N, 4), scores (N,).

    Returns kept indices (K,) int64 by descending score (ties: lower index first).
    """
    return _run_rects(boxes, scores, None, iou_threshold, PAIR_BUDGET)


def batched_nms_2d(boxes: np.ndarray, scores: np.ndarray, groups: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS of image boxes within each group (e.g. class or camera), ``groups`` (N,).

    Returns kept indices (K,) int64 in global descending-score order (ties: lower index first).
    """
    return _run_rects(boxes, scores, groups, iou_threshold, PAIR_BUDGET)
