"""The nuScenes detection metric (mAP, TP errors, NDS), equal to nuscenes-devkit 1.2.0.

Public API (``gt`` / ``pred`` are :class:`~labelfactory.eval.boxes.EvalBoxes`)::

    md = accumulate(gt, pred, "car", dist_th=2.0)             # MetricData: 101-point curves
    ap = calc_ap(md, min_recall=0.1, min_precision=0.1)        # float
    ate = calc_tp(md, min_recall=0.1, metric_name="trans_err") # float
    metrics = evaluate(gt, pred)                               # DetectionMetrics: mAP, NDS, ...
    metrics.ap_seen(split), metrics.ap_unseen(split)

``accumulate`` takes any distance (``dist_fcn="iou_3d"`` with ``dist_th = 1 - IoU``);
:func:`accumulate_thresholds` does several thresholds in one matching pass. Every formula
follows ``docs/nuscenes-eval.md`` and ``nuscenes/eval/detection/{algo,data_classes}.py``
operation by operation, so results agree with the devkit to the last bit or two (the
remaining differences come from numpy's ``arctan2``/quaternion kernels when comparing against
a devkit run on a different numpy build).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from labelfactory.classes import CLASSES, HALF_TURN_SYMMETRIC, HEADINGLESS, Split, check_class
from labelfactory.errors import DataError
from labelfactory.eval.boxes import EvalBoxes
from labelfactory.eval.config import DetectionConfig
from labelfactory.eval.constants import RECALL_POINTS, TP_EXCLUSIONS, TP_METRICS
from labelfactory.eval.matching import (
    DistanceFunction,
    Matching,
    SampleIndex,
    factorize_samples,
    center_distance,
    match,
    planar_norm,
)


@dataclass(frozen=True)
class MetricData:
    """Interpolated curves of one (class, threshold), devkit ``DetectionMetricData``.

    All arrays are (101,), sampled at recall ``0, 0.01, ..., 1``: ``precision``, ``confidence``
    (score at that recall, 0 past the maximum recall) and the cumulative-mean TP errors
    ``trans_err`` (m), ``vel_err`` (m/s), ``scale_err`` (1 - aligned IoU), ``orient_err`` (rad),
    ``attr_err`` (1 - accuracy).
    """

    recall: np.ndarray
    precision: np.ndarray
    confidence: np.ndarray
    trans_err: np.ndarray
    vel_err: np.ndarray
    scale_err: np.ndarray
    orient_err: np.ndarray
    attr_err: np.ndarray

    @classmethod
    def no_predictions(cls) -> "MetricData":
        """Curves of a class without GT or without any match: precision 0, errors 1."""
        ones = np.ones(RECALL_POINTS)
        return cls(np.linspace(0, 1, RECALL_POINTS), np.zeros(RECALL_POINTS), np.zeros(RECALL_POINTS),
                   ones, ones.copy(), ones.copy(), ones.copy(), ones.copy())

    @property
    def max_recall_ind(self) -> int:
        """Index of the maximum achieved recall (last non-zero confidence), 0 if none."""
        non_zero = np.nonzero(self.confidence)[0]
        return int(non_zero[-1]) if len(non_zero) else 0

    @property
    def max_recall(self) -> float:
        return float(self.recall[self.max_recall_ind])

    def serialize(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in ("recall", "precision", "confidence", *_ERROR_FIELDS)}


_ERROR_FIELDS = ("trans_err", "vel_err", "scale_err", "orient_err", "attr_err")


# ---------------------------------------------------------------------------------------------
# accumulate
# ---------------------------------------------------------------------------------------------
def accumulate(
    gt: EvalBoxes,
    pred: EvalBoxes,
    class_name: str,
    dist_th: float,
    dist_fcn: str | DistanceFunction = center_distance,
    sample_order: Sequence[str] | None = None,
) -> MetricData:
    """Match ``class_name`` at ``dist_th`` and build its :class:`MetricData` (devkit ``accumulate``).

    ``dist_fcn``: ``center_distance`` (official), ``"iou_3d"`` or any pairwise distance (see
    :mod:`labelfactory.eval.matching`); the TP translation error is always the centre distance.
    ``sample_order``: order of the samples in the results file; default first appearance in
    ``pred``. Only the order of predictions with tied scores in different samples depends on it.
    """
    return accumulate_thresholds(gt, pred, class_name, (dist_th,), dist_fcn, sample_order)[float(dist_th)]


def accumulate_thresholds(
    gt: EvalBoxes,
    pred: EvalBoxes,
    class_name: str,
    dist_ths: Sequence[float],
    dist_fcn: str | DistanceFunction = center_distance,
    sample_order: Sequence[str] | None = None,
    index: SampleIndex | None = None,
) -> dict[float, MetricData]:
    """:func:`accumulate` for several thresholds sharing one matching pass: ``{dist_th: MetricData}``."""
    m = match(gt, pred, class_name, dist_ths, dist_fcn, sample_order, index)
    return {th: metric_data_from_matching(m, t, gt, pred) for t, th in enumerate(m.dist_ths)}


def metric_data_from_matching(m: Matching, t: int, gt: EvalBoxes, pred: EvalBoxes) -> MetricData:
    """Precision/recall and TP-error curves of threshold ``m.dist_ths[t]`` (devkit ``accumulate`` tail)."""
    if m.npos == 0:
        return MetricData.no_predictions()
    tp_mask = m.gt_rows[t] >= 0
    if not tp_mask.any():
        return MetricData.no_predictions()

    conf = pred.score[m.pred_rows]
    tp = np.cumsum(tp_mask).astype(float)
    fp = np.cumsum(~tp_mask).astype(float)
    prec = tp / (fp + tp)
    rec = tp / float(m.npos)
    rec_interp = np.linspace(0, 1, RECALL_POINTS)
    prec_i = np.interp(rec_interp, rec, prec, right=0)
    conf_i = np.interp(rec_interp, rec, conf, right=0)

    p_rows = m.pred_rows[tp_mask]
    g_rows = m.gt_rows[t][tp_mask]
    match_conf = conf[tp_mask]
    errors = tp_errors(gt, g_rows, pred, p_rows, m.class_name)
    curves = {
        key: np.interp(conf_i[::-1], match_conf[::-1], cummean(values)[::-1])[::-1] for key, values in errors.items()
    }
    return MetricData(recall=rec_interp, precision=prec_i, confidence=conf_i, **curves)


def tp_errors(gt: EvalBoxes, g_rows: np.ndarray, pred: EvalBoxes, p_rows: np.ndarray, class_name: str) -> dict[str, np.ndarray]:
    """Per-match TP errors of matched pairs ``(gt[g_rows[i]], pred[p_rows[i]])``, each (M,).

    ``trans_err``: xy centre distance; ``vel_err``: L2 of the velocity difference (NaN when
    either is unknown); ``scale_err``: 1 - IoU of the boxes aligned at a common centre and
    heading; ``orient_err``: |yaw difference| wrapped with period pi for barriers, 2 pi else;
    ``attr_err``: 1 - [attributes equal], NaN when the GT has no attribute.
    """
    trans = planar_norm(pred.translation[p_rows, :2] - gt.translation[g_rows, :2])
    vel = planar_norm(pred.velocity[p_rows] - gt.velocity[g_rows])

    sa, sr = gt.size[g_rows], pred.size[p_rows]
    min_wlh = np.minimum(sa, sr)
    vol_a = sa[:, 0] * sa[:, 1] * sa[:, 2]
    vol_r = sr[:, 0] * sr[:, 1] * sr[:, 2]
    inter = min_wlh[:, 0] * min_wlh[:, 1] * min_wlh[:, 2]
    scale = 1 - inter / (vol_a + vol_r - inter)

    period = np.pi if class_name in HALF_TURN_SYMMETRIC else 2 * np.pi
    orient = np.abs(angle_diff(gt.yaw[g_rows], pred.yaw[p_rows], period))

    gt_attr = gt.attribute[g_rows]
    acc = np.where(gt_attr == "", np.nan, (gt_attr == pred.attribute[p_rows]).astype(float))
    return {"trans_err": trans, "vel_err": vel, "scale_err": scale, "orient_err": orient, "attr_err": 1 - acc}


def angle_diff(x: np.ndarray, y: np.ndarray, period: float) -> np.ndarray:
    """Signed smallest difference ``x - y`` (rad) modulo ``period``, in ``(-pi, pi]`` (devkit ``angle_diff``)."""
    diff = (np.asarray(x, dtype=np.float64) - y + period / 2) % period - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def box_errors(pred: np.ndarray, gt: np.ndarray, classes: list[str]) -> dict[str, np.ndarray]:
    """Per-pair errors of ``pred`` vs ``gt`` (both (N, 7)) of ``classes`` (N,), with the devkit's
    semantics: BEV centre distance (m), scale error ``1 - IoU`` of the centred, aligned boxes, and
    yaw error (rad; period pi for :data:`HALF_TURN_SYMMETRIC`, NaN for :data:`HEADINGLESS`)."""
    inter = np.prod(np.minimum(pred[:, 3:6], gt[:, 3:6]), axis=1)
    union = np.prod(pred[:, 3:6], axis=1) + np.prod(gt[:, 3:6], axis=1) - inter
    yaw = np.array([np.nan if c in HEADINGLESS else abs(angle_diff(p, g, np.pi if c in HALF_TURN_SYMMETRIC else 2 * np.pi))
                    for p, g, c in zip(pred[:, 6], gt[:, 6], classes)], dtype=np.float64)
    return {
        "center": np.hypot(pred[:, 0] - gt[:, 0], pred[:, 1] - gt[:, 1]),
        "scale": 1.0 - inter / union,
        "yaw": yaw,
    }


def mean_error(err: np.ndarray) -> float | None:
    """Mean of the finite entries of per-pair errors (:func:`box_errors`), None when there are none
    (e.g. the yaw of cones)."""
    return float(np.nanmean(err)) if np.isfinite(err).any() else None


def cummean(x: np.ndarray) -> np.ndarray:
    """NaN-aware cumulative mean; all-NaN input gives ones (devkit ``cummean``)."""
    x = np.asarray(x)
    if np.isnan(x).sum() == len(x):
        return np.ones(len(x))
    sum_vals = np.nancumsum(x.astype(float))
    count_vals = np.cumsum(~np.isnan(x))
    return np.divide(sum_vals, count_vals, out=np.zeros_like(sum_vals), where=count_vals != 0)


# ---------------------------------------------------------------------------------------------
# calc_ap / calc_tp
# ---------------------------------------------------------------------------------------------
def calc_ap(md: MetricData, min_recall: float = 0.1, min_precision: float = 0.1) -> float:
    """AP: mean of ``max(precision - min_precision, 0)`` over recall > ``min_recall``, / (1 - min_precision)."""
    if not 0 <= min_precision < 1 or not 0 <= min_recall <= 1:
        raise ValueError(f"need 0 <= min_precision < 1 and 0 <= min_recall <= 1, got {min_precision}, {min_recall}")
    prec = np.copy(md.precision)
    prec = prec[round(100 * min_recall) + 1 :]
    prec -= min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def calc_tp(md: MetricData, min_recall: float = 0.1, metric_name: str = "trans_err") -> float:
    """Mean TP error over recall bins ``(min_recall, max_recall]``; 1.0 when the max recall is lower."""
    if metric_name not in TP_METRICS:
        raise ValueError(f"unknown TP metric {metric_name!r}, use one of {TP_METRICS}")
    first_ind = round(100 * min_recall) + 1
    last_ind = md.max_recall_ind
    if last_ind < first_ind:
        return 1.0
    return float(np.mean(getattr(md, metric_name)[first_ind : last_ind + 1]))


# ---------------------------------------------------------------------------------------------
# DetectionMetrics / evaluate
# ---------------------------------------------------------------------------------------------
@dataclass
class DetectionMetrics:
    """Per-class APs and TP errors with the devkit's summaries (``DetectionMetrics``).

    ``label_aps[class][dist_th]``: AP; ``label_tp_errors[class][metric]``: TP error (NaN where
    :data:`~labelfactory.eval.constants.TP_EXCLUSIONS` excludes it); ``metric_data[(class,
    dist_th)]``: the curves. Means run over ``classes`` (all 10 for the official numbers).
    """

    config: DetectionConfig
    classes: tuple[str, ...]
    label_aps: dict[str, dict[float, float]] = field(default_factory=dict)
    label_tp_errors: dict[str, dict[str, float]] = field(default_factory=dict)
    metric_data: dict[tuple[str, float], MetricData] = field(default_factory=dict, repr=False)

    @property
    def mean_dist_aps(self) -> dict[str, float]:
        """AP per class, averaged over the distance thresholds."""
        return {c: float(np.mean(list(self.label_aps[c].values()))) for c in self.classes}

    @property
    def mean_ap(self) -> float:
        return float(np.mean(list(self.mean_dist_aps.values())))

    @property
    def tp_errors(self) -> dict[str, float]:
        """Mean TP error per metric over classes, NaN-excluded (``mATE``, ... in :data:`TP_METRICS` order)."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN metric -> NaN, as in the devkit
            return {m: float(np.nanmean([self.label_tp_errors[c][m] for c in self.classes])) for m in TP_METRICS}

    @property
    def tp_scores(self) -> dict[str, float]:
        """``max(0, 1 - mTP)`` per metric (NaN mean error -> 0, as the devkit's ``max``)."""
        return {m: max(0.0, 1.0 - e) for m, e in self.tp_errors.items()}

    @property
    def nd_score(self) -> float:
        """NDS = (w mAP + sum of TP scores) / (w + 5), w = ``config.mean_ap_weight``."""
        total = float(self.config.mean_ap_weight * self.mean_ap + np.sum(list(self.tp_scores.values())))
        return total / float(self.config.mean_ap_weight + len(self.tp_scores))

    def ap_over(self, classes: Iterable[str]) -> float:
        """Mean of the per-class APs (over thresholds) of ``classes`` (NaN for an empty list)."""
        aps = self.mean_dist_aps
        chosen = [check_class(c, where="ap_over") for c in classes]
        for c in chosen:
            if c not in aps:
                raise DataError(f"class {c!r} was not evaluated", where="DetectionMetrics",
                                fix="evaluate with classes including it")
        return float(np.mean([aps[c] for c in chosen])) if chosen else float("nan")

    def ap_seen(self, split: Split) -> float:
        """AP averaged over the split's seen (base) classes."""
        return self.ap_over(split.seen)

    def ap_unseen(self, split: Split) -> float:
        """AP averaged over the split's unseen (novel) classes."""
        return self.ap_over(split.unseen)

    def serialize(self) -> dict:
        """The devkit's ``DetectionMetrics.serialize()`` keys (without ``eval_time``)."""
        return {
            "label_aps": {c: {str(k): v for k, v in d.items()} for c, d in self.label_aps.items()},
            "mean_dist_aps": self.mean_dist_aps,
            "mean_ap": self.mean_ap,
            "label_tp_errors": self.label_tp_errors,
            "tp_errors": self.tp_errors,
            "tp_scores": self.tp_scores,
            "nd_score": self.nd_score,
            "cfg": self.config.serialize(),
        }


def evaluate(
    gt: EvalBoxes,
    pred: EvalBoxes,
    config: DetectionConfig | None = None,
    classes: Sequence[str] = CLASSES,
    apply_filters: bool = True,
    bike_racks: Mapping[str, np.ndarray] | None = None,
    sample_order: Sequence[str] | None = None,
) -> DetectionMetrics:
    """The full nuScenes detection evaluation (devkit ``DetectionEval``), returns :class:`DetectionMetrics`.

    1. refuses samples with more than ``config.max_boxes_per_sample`` predictions (as the
       devkit's loader does);
    2. if ``apply_filters``: :func:`~labelfactory.eval.filter.filter_eval_boxes` on GT and
       predictions (class range on ``ego_translation``, GT with 0 points, bicycles/motorcycles
       inside ``bike_racks``);
    3. per class and threshold: match + curves, AP (``calc_ap``) and, at ``dist_th_tp``, the TP
       errors with the barrier/cone exclusions.

    ``classes``: the classes to evaluate and average over; the official numbers use all 10 (a
    class without GT scores AP 0 and errors 1, as in the devkit). Predictions and GT must share
    one frame (see :meth:`EvalBoxes.from_boxes`).
    """
    from labelfactory.eval.filter import filter_eval_boxes

    cfg = config or DetectionConfig.cvpr_2019()
    classes = tuple(check_class(c, where="evaluate classes") for c in classes)
    check_max_boxes_per_sample(pred, cfg.max_boxes_per_sample)
    if apply_filters:
        gt = filter_eval_boxes(gt, cfg.class_range, bike_racks)
        pred = filter_eval_boxes(pred, cfg.class_range, bike_racks)
    index = SampleIndex.build(gt, pred, sample_order)
    metrics = DetectionMetrics(config=cfg, classes=classes)
    for class_name in classes:
        mds = accumulate_thresholds(gt, pred, class_name, cfg.dist_ths, cfg.dist_fcn, index=index)
        metrics.label_aps[class_name] = {}
        for dist_th, md in mds.items():
            metrics.metric_data[(class_name, dist_th)] = md
            metrics.label_aps[class_name][dist_th] = calc_ap(md, cfg.min_recall, cfg.min_precision)
        md_tp = mds[float(cfg.dist_th_tp)]
        excluded = TP_EXCLUSIONS.get(class_name, frozenset())
        metrics.label_tp_errors[class_name] = {
            m: float("nan") if m in excluded else calc_tp(md_tp, cfg.min_recall, m) for m in TP_METRICS
        }
    return metrics


def check_max_boxes_per_sample(pred: EvalBoxes, limit: int) -> None:
    """Raise :class:`DataError` if a sample holds more than ``limit`` predictions."""
    if len(pred) <= limit:
        return
    codes = factorize_samples(pred.sample, {})
    counts = np.bincount(codes)
    if counts.max() > limit:
        worst = int(np.argmax(counts))
        sample = pred.sample[np.flatnonzero(codes == worst)[0]]
        raise DataError(
            f"sample {sample!r} has {counts[worst]} predictions, the devkit allows at most {limit}",
            where=pred.source,
            fix=f"keep the {limit} highest-scoring boxes per sample before evaluation/export",
        )
