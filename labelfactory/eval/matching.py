"""Greedy prediction-to-GT matching with the devkit's exact order semantics, vectorised.

The devkit (``nuscenes/eval/detection/algo.py::accumulate``) matches one class at a time:

1. ``plist`` = the class's predictions over the samples concatenated in results order (a
   sample's boxes in their row order);
2. they are processed in descending score, ``sorted((score_i, i))[::-1]``, so a score tie goes
   to the **larger** list index first;
3. each prediction takes the closest not-yet-taken GT of its class *in its own sample*
   (``d < best`` with strict ``<``: of equidistant GT the first in row order wins) and is a TP
   iff that distance is ``< dist_th`` (strict).

Because a prediction only competes for GT of its own sample, the global greedy pass equals
independent per-sample greedy passes, each in the global processing order. :func:`match`
exploits this: step ``k`` handles the ``k``-th prediction of *every* sample at once with array
operations (a loop over the largest per-sample count, not over predictions), for all
thresholds together.

Distances are pluggable (:data:`DISTANCE_FUNCTIONS`): ``center_distance`` is the official
metric (xy L2, computed with numpy's dot kernel so it is bit-identical to the devkit's
``np.linalg.norm``); ``iou_3d`` is ``1 - IoU3D`` so an IoU threshold ``t`` is the distance
threshold ``1 - t`` (a match needs ``IoU > t``, strict like the devkit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from labelfactory.classes import CLASS_INDEX, CLASSES, check_class
from labelfactory.errors import ConfigError, DataError
from labelfactory.eval.boxes import EvalBoxes

#: ``dist_fcn(pred, gt) -> (len(pred), len(gt))`` pairwise distances between the boxes of one
#: sample; smaller is better, NaN counts as "never matches".
DistanceFunction = Callable[[EvalBoxes, EvalBoxes], np.ndarray]


def planar_norm(diff: np.ndarray) -> np.ndarray:
    """L2 norm over the last axis of size 2, ``(..., 2) -> (...)``.

    Uses numpy's dot kernel (``np.vecdot``, or ``matmul`` on numpy 1.x), the kernel behind the
    devkit's ``np.linalg.norm`` of a 2-vector, so results are bit-identical to the devkit's
    (a plain ``sqrt(x*x + y*y)`` differs in the last bit for ~8% of inputs where the kernel
    fuses multiply-adds).
    """
    d = np.ascontiguousarray(diff, dtype=np.float64)
    if hasattr(np, "vecdot"):
        return np.sqrt(np.vecdot(d, d))
    return np.sqrt((d[..., None, :] @ d[..., :, None])[..., 0, 0])


def center_distance(pred: EvalBoxes, gt: EvalBoxes) -> np.ndarray:
    """Pairwise xy centre distance (m), ``(P, G)``: the official nuScenes matching distance."""
    return planar_norm(pred.translation[:, None, :2] - gt.translation[None, :, :2])


def iou_3d_distance(pred: EvalBoxes, gt: EvalBoxes) -> np.ndarray:
    """Pairwise ``1 - 3D IoU`` of rotated boxes, ``(P, G)`` (``labelfactory.geometry.iou.iou_3d``).

    Use ``dist_th = 1 - iou_threshold``: a prediction then matches when ``IoU > iou_threshold``.
    """
    from labelfactory.geometry.iou import iou_3d  # imported lazily: optional for centre matching

    if len(pred) == 0 or len(gt) == 0:
        return np.zeros((len(pred), len(gt)))
    return 1.0 - np.asarray(iou_3d(pred.to_boxes(), gt.to_boxes()), dtype=np.float64)


#: Distance functions by the name used in :class:`~labelfactory.eval.config.DetectionConfig`.
DISTANCE_FUNCTIONS: Mapping[str, DistanceFunction] = {
    "center_distance": center_distance,
    "iou_3d": iou_3d_distance,
}


def distance_function(name_or_fcn: str | DistanceFunction) -> DistanceFunction:
    """Resolve a distance-function name (or pass a callable through)."""
    if callable(name_or_fcn):
        return name_or_fcn
    if name_or_fcn not in DISTANCE_FUNCTIONS:
        raise ConfigError(
            f"unknown distance function {name_or_fcn!r}",
            where="eval config dist_fcn",
            fix=f"use one of {sorted(DISTANCE_FUNCTIONS)}",
        )
    return DISTANCE_FUNCTIONS[name_or_fcn]


# ---------------------------------------------------------------------------------------------
# Sample index: integer codes shared by GT and predictions, computed once per evaluation.
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SampleIndex:
    """Integer sample and class codes of one (``gt``, ``pred``) pair, built once per evaluation.

    ``gt_code`` / ``pred_code``: sample codes in devkit concatenation order (``sample_order``
    first, then first appearance in ``pred``, then GT-only samples). ``pred_order``: prediction
    rows in devkit list order (samples by code, rows of a sample in row order). ``gt_class`` /
    ``pred_class``: indices into ``CLASSES``. Build with :meth:`build` and pass it to
    :func:`match` for many classes of the *same* boxes.
    """

    gt_code: np.ndarray  # (N_gt,) int64
    pred_code: np.ndarray  # (N_pred,) int64
    pred_order: np.ndarray  # (N_pred,) int64 row indices of pred
    num_samples: int
    gt_class: np.ndarray  # (N_gt,) int8 index into CLASSES
    pred_class: np.ndarray  # (N_pred,) int8 index into CLASSES

    @classmethod
    def build(cls, gt: EvalBoxes, pred: EvalBoxes, sample_order: Sequence[str] | None = None) -> "SampleIndex":
        lut: dict[str, int] = {}
        if sample_order is not None:
            for s in sample_order:
                lut.setdefault(str(s), len(lut))
            n_ordered = len(lut)
        pred_code = factorize_samples(pred.sample, lut)
        if sample_order is not None and len(lut) > n_ordered:
            extra = next(s for s, c in lut.items() if c >= n_ordered)
            raise DataError(
                f"prediction sample {extra!r} is not in sample_order",
                where=pred.source,
                fix="list every prediction sample in sample_order (the results-file order)",
            )
        gt_code = factorize_samples(gt.sample, lut)
        if pred_code.size and np.any(np.diff(pred_code) < 0):
            pred_order = np.argsort(pred_code, kind="stable")
        else:
            pred_order = np.arange(pred_code.size)
        return cls(gt_code, pred_code, pred_order, len(lut), class_codes(gt.name), class_codes(pred.name))


def class_codes(names: np.ndarray) -> np.ndarray:
    """Index of each name in :data:`~labelfactory.classes.CLASSES` (names are validated), int8."""
    codes = np.full(names.shape[0], -1, dtype=np.int8)
    for i, c in enumerate(CLASSES):
        codes[names == c] = i
    return codes


def factorize_samples(samples: np.ndarray, lut: dict[str, int]) -> np.ndarray:
    """Codes of ``samples`` from ``lut`` (extended in first-appearance order); O(runs) Python work."""
    n = samples.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.concatenate([[True], samples[1:] != samples[:-1]]))
    heads = [lut.setdefault(s, len(lut)) for s in samples[starts].tolist()]
    return np.repeat(np.asarray(heads, dtype=np.int64), np.diff(np.append(starts, n)))


# ---------------------------------------------------------------------------------------------
# Matching
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Matching:
    """Result of greedy matching of one class at several thresholds.

    ``pred_rows`` (P,): rows of ``pred`` with ``name == class_name`` in devkit processing order
    (descending score, ties to the later list index). ``gt_rows`` (T, P): for threshold
    ``dist_ths[t]``, the ``gt`` row matched by each of those predictions, -1 for a false
    positive. ``npos``: number of GT boxes of the class. ``distance`` (T, P): the matching
    distance of each TP (NaN for FPs).
    """

    class_name: str
    dist_ths: tuple[float, ...]
    npos: int
    pred_rows: np.ndarray
    gt_rows: np.ndarray
    distance: np.ndarray

    def threshold_index(self, dist_th: float) -> int:
        try:
            return self.dist_ths.index(float(dist_th))
        except ValueError:
            raise ConfigError(f"threshold {dist_th} was not matched (have {self.dist_ths})",
                              fix="pass it in dist_ths") from None

    def is_tp(self, dist_th: float) -> np.ndarray:
        """(P,) bool: which predictions (in processing order) are true positives at ``dist_th``."""
        return self.gt_rows[self.threshold_index(dist_th)] >= 0

    def matched_gt_rows(self, dist_th: float) -> np.ndarray:
        """Sorted ``gt`` rows matched at ``dist_th`` (for recall of individual GT boxes)."""
        rows = self.gt_rows[self.threshold_index(dist_th)]
        return np.sort(rows[rows >= 0])


def match(
    gt: EvalBoxes,
    pred: EvalBoxes,
    class_name: str,
    dist_ths: Sequence[float],
    dist_fcn: str | DistanceFunction = center_distance,
    sample_order: Sequence[str] | None = None,
    index: SampleIndex | None = None,
) -> Matching:
    """Greedy-match the predictions of ``class_name`` to its GT at every threshold in ``dist_ths``.

    Exactly the devkit's matching (module docstring), for all thresholds in one pass.
    ``sample_order``: order in which samples are concatenated (the results-file order); default
    first appearance in ``pred``. ``index``: a prebuilt :class:`SampleIndex` (then
    ``sample_order`` is ignored).
    """
    check_class(class_name, where="eval match")
    fcn = distance_function(dist_fcn)
    ths = np.asarray([float(t) for t in dist_ths], dtype=np.float64)
    idx = index if index is not None else SampleIndex.build(gt, pred, sample_order)

    code = CLASS_INDEX[class_name]
    gt_class_rows = np.flatnonzero(idx.gt_class == code)
    npos = int(gt_class_rows.size)
    list_rows = idx.pred_order[idx.pred_class[idx.pred_order] == code]
    n_pred = list_rows.size
    # sorted((score, i))[::-1]: score descending, ties -> larger list index first.
    order = np.lexsort((np.arange(n_pred), pred.score[list_rows]))[::-1]
    pred_rows = list_rows[order]
    gt_rows = np.full((ths.size, n_pred), -1, dtype=np.int64)
    distance = np.full((ths.size, n_pred), np.nan)
    if npos == 0 or n_pred == 0:
        return Matching(class_name, tuple(ths.tolist()), npos, pred_rows, gt_rows, distance)

    table, counts = _gt_table(idx.gt_code[gt_class_rows], gt_class_rows, idx.num_samples)
    pred_sample = idx.pred_code[pred_rows]
    live = np.flatnonzero(counts[pred_sample] > 0)  # processing positions whose sample has GT
    if live.size:
        if fcn is center_distance:
            dist_of = _center_distance_provider(gt, pred, table, pred_rows)
        else:
            dist_of = _pairwise_distance_provider(gt, pred, table, pred_rows, live, pred_sample, fcn)
        slot, best = _greedy(live, pred_sample, table.shape, ths, dist_of)
        hit = slot >= 0
        t_i, p_i = np.nonzero(hit)
        gt_rows[t_i, p_i] = table[pred_sample[p_i], slot[t_i, p_i]]
        distance[t_i, p_i] = best[t_i, p_i]
    return Matching(class_name, tuple(ths.tolist()), npos, pred_rows, gt_rows, distance)


def _gt_table(codes: np.ndarray, rows: np.ndarray, num_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """GT rows per sample, padded: ``table[s, j]`` = j-th class GT row of sample s (row order) or -1."""
    order = np.argsort(codes, kind="stable")
    codes, rows = codes[order], rows[order]
    counts = np.bincount(codes, minlength=num_samples)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(codes.size) - starts[codes]
    table = np.full((num_samples, int(counts.max())), -1, dtype=np.int64)
    table[codes, slot] = rows
    return table, counts


def _center_distance_provider(gt: EvalBoxes, pred: EvalBoxes, table: np.ndarray, pred_rows: np.ndarray):
    valid = table >= 0
    gt_xy = gt.translation[np.where(valid, table, 0), :2]  # (S, G, 2)
    pred_xy = pred.translation[pred_rows, :2]

    def dist_of(positions: np.ndarray, samples: np.ndarray) -> np.ndarray:
        d = planar_norm(pred_xy[positions, None, :] - gt_xy[samples])
        return np.where(valid[samples], d, np.inf)

    return dist_of


def _pairwise_distance_provider(gt, pred, table, pred_rows, live, pred_sample, fcn):
    """Precompute ``fcn`` per sample into a padded ``(len(live), G)`` matrix (NaN -> inf)."""
    local = np.full(pred_rows.size, -1, dtype=np.int64)
    local[live] = np.arange(live.size)
    dist = np.full((live.size, table.shape[1]), np.inf)
    by_sample = live[np.argsort(pred_sample[live], kind="stable")]
    samples = pred_sample[by_sample]
    bounds = np.flatnonzero(np.concatenate([[True], samples[1:] != samples[:-1], [True]]))
    for a, b in zip(bounds[:-1], bounds[1:]):
        s = samples[a]
        g_rows = table[s][table[s] >= 0]
        positions = by_sample[a:b]
        d = np.asarray(fcn(pred.select(pred_rows[positions]), gt.select(g_rows)), dtype=np.float64)
        if d.shape != (positions.size, g_rows.size):
            raise DataError(
                f"distance function returned shape {d.shape}, expected {(positions.size, g_rows.size)}",
                where=getattr(fcn, "__name__", "dist_fcn"),
                fix="return pairwise distances (len(pred), len(gt))",
            )
        dist[local[positions], : g_rows.size] = np.where(np.isnan(d), np.inf, d)

    def dist_of(positions: np.ndarray, samples: np.ndarray) -> np.ndarray:
        return dist[local[positions]]

    return dist_of


def _greedy(live, pred_sample, table_shape, ths, dist_of):
    """Per-sample greedy passes, all samples and thresholds at once.

    ``live``: processing positions (ascending = processing order) of predictions whose sample
    has GT. Returns ``slot`` (T, P) GT slot per TP (-1 otherwise) and ``best`` (T, P) distances.
    """
    n_pos = pred_sample.size
    samples = pred_sample[live]
    # rank of each live prediction within its sample, in processing order
    by_sample = np.argsort(samples, kind="stable")
    sorted_samples = samples[by_sample]
    group_start = np.flatnonzero(np.concatenate([[True], sorted_samples[1:] != sorted_samples[:-1]]))
    group_len = np.diff(np.append(group_start, samples.size))
    rank = np.empty(samples.size, dtype=np.int64)
    rank[by_sample] = np.arange(samples.size) - np.repeat(group_start, group_len)
    by_rank = np.argsort(rank, kind="stable")
    rank_bounds = np.concatenate([[0], np.cumsum(np.bincount(rank))])

    n_th = ths.size
    taken = np.zeros((n_th, *table_shape), dtype=bool)
    slot = np.full((n_th, n_pos), -1, dtype=np.int64)
    best = np.full((n_th, n_pos), np.nan)
    for k in range(rank_bounds.size - 1):
        step = by_rank[rank_bounds[k] : rank_bounds[k + 1]]
        positions, s = live[step], samples[step]
        d = dist_of(positions, s)  # (n, G)
        masked = np.where(taken[:, s, :], np.inf, d[None])  # (T, n, G)
        j = np.argmin(masked, axis=2)  # first minimum = first GT in row order
        dmin = np.take_along_axis(masked, j[..., None], axis=2)[..., 0]
        t_i, n_i = np.nonzero(dmin < ths[:, None])
        taken[t_i, s[n_i], j[t_i, n_i]] = True
        slot[t_i, positions[n_i]] = j[t_i, n_i]
        best[t_i, positions[n_i]] = dmin[t_i, n_i]
    return slot, best
