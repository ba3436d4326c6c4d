"""Proposal / label quality against full GT: the numbers behind ``labelfactory report proposals``.

All matching and AP come from :mod:`labelfactory.eval` (devkit-exact greedy matching, 101-point
AP with the 0.1 recall / precision clips). What this module adds, per class and per seen /
unseen group:

* **AP** with nuScenes centre-distance matching at 0.5 / 1 / 2 / 4 m and with 3D-IoU matching
  at 0.25 / 0.5 (``dist = 1 - IoU``, a match needs ``IoU > t``);
* **precision / recall at 2 m** over *all* proposals of the class (no score cut): the final
  precision ``TP / #proposals`` and the maximum recall ``TP / #GT``;
* **errors of the 2 m matches**, plain means over matched pairs (not the devkit's
  recall-interpolated TP curves): centre distance (m), ``1 - aligned IoU`` and absolute
  ``l, w, h`` differences (m), yaw error modulo 2 pi and modulo pi (heading is often ambiguous);
* **class-agnostic AR@K** (OP3Det-style): per frame the top-K proposals by score regardless of
  class, greedy-matched to *all* GT by 3D IoU; recall at IoU 0.25, 0.30, ..., 0.75, averaged;
* **recall vs distance**: class-aware recall at 2 m of the GT in 10 m bins of distance from the
  LiDAR origin.

Groups are ``all``, ``seen`` and ``unseen`` (of the split); a group metric is the mean over the
group's classes that have GT. Filtering follows the devkit: GT boxes with ``num_points == 0``
are dropped, and with ``class_range`` GT and proposals at a BEV distance ``>= class_range[c]``
from the LiDAR origin are dropped (the devkit measures from the ego origin, ~1 m away).
"""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa

from labelfactory.classes import CLASS_INDEX, CLASSES, Split
from labelfactory.errors import SchemaError
from labelfactory.eval.boxes import EvalBoxes
from labelfactory.eval.filter import class_range_mask, ego_distance
from labelfactory.eval.matching import SampleIndex, center_distance, match
from labelfactory.eval.nuscenes import angle_diff, calc_ap, metric_data_from_matching, tp_errors
from labelfactory.geometry.boxes import BOX_COLUMNS
from labelfactory.report.model import ClassQuality, ExampleFrame, GroupQuality, ProposalReport
from labelfactory.schemas.codecs import box_array

CENTER_THS: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
IOU_THS: tuple[float, ...] = (0.25, 0.5)
TP_DIST_TH = 2.0
MIN_RECALL = 0.1
MIN_PRECISION = 0.1
AR_KS: tuple[int, ...] = (100, 1000)
AR_IOU_THS: tuple[float, ...] = tuple(round(0.25 + 0.05 * i, 2) for i in range(11))
#: Lower edges of the recall-vs-distance bins (m); the last bin is open ("50+ m").
DISTANCE_EDGES: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0)
#: Proposals of the example frame kept for the report's BEV (highest scores).
EXAMPLE_MAX_PROPOSALS = 150
GROUPS: tuple[str, ...] = ("all", "seen", "unseen")

_GT_COLUMNS = ("frame_id", "class_name", *BOX_COLUMNS, "num_points")
_PROPOSAL_COLUMNS = ("frame_id", "class_name", *BOX_COLUMNS, "score")
# EvalBoxes only accepts vocabulary names; class-agnostic matching relabels everything to one.
_AGNOSTIC = CLASSES[0]


def proposal_report(
    gt: pa.Table,
    proposals: pa.Table,
    split: Split,
    *,
    frames: list[str],
    class_range: dict[str, float] | None = None,
    detector: str = "not stated",
    example_frame: str | None = None,
) -> ProposalReport:
    """Score ``proposals`` against ``gt`` over ``frames``.

    ``gt``: rows ``frame_id, class_name, x, y, z, l, w, h, yaw, num_points`` (lidar frame, the
    box convention). ``proposals``: ``schemas.PROPOSALS`` or ``schemas.LABELS`` rows (needs
    ``frame_id, class_name, x..yaw, score``; ``method`` / ``source`` name the source in the
    BEV). Rows of frames outside ``frames`` are left out and counted in ``counts``, as are
    proposals whose class is not in the vocabulary (they count for class-agnostic AR only).
    ``class_range``: class -> max BEV distance (m), e.g. the devkit's
    ``CVPR_2019_CLASS_RANGE``; None keeps every distance. ``example_frame``: frame for the BEV
    (default: the one with the most GT).
    """
    _check_columns(gt, _GT_COLUMNS, "gt table")
    _check_columns(proposals, _PROPOSAL_COLUMNS, "proposals table")
    frames = list(dict.fromkeys(str(f) for f in frames))
    wanted = set(frames)
    counts: dict[str, int] = {}

    g_frame, g_name, g_boxes = _columns(gt)
    in_frames = np.isin(g_frame, list(wanted))
    counts["gt_outside_frames"] = int((~in_frames).sum())
    g_pts = gt.column("num_points").to_numpy(zero_copy_only=False).astype(np.int64)
    empty_gt = in_frames & (g_pts == 0)
    counts["gt_without_points"] = int(empty_gt.sum())
    keep = in_frames & ~empty_gt
    gt_all = _eval_boxes(g_frame[keep], g_name[keep], g_boxes[keep], num_pts=g_pts[keep], source="gt table")

    p_frame, p_name, p_boxes = _columns(proposals)
    p_score = proposals.column("score").to_numpy(zero_copy_only=False).astype(np.float64)
    p_source = _sources(proposals)
    in_frames = np.isin(p_frame, list(wanted))
    counts["proposals_outside_frames"] = int((~in_frames).sum())
    known = np.array([n in CLASS_INDEX for n in p_name], dtype=bool)
    counts["proposals_unknown_class"] = int((in_frames & ~known).sum())
    agn_rows = np.flatnonzero(in_frames)
    pred_agn = _eval_boxes(p_frame[agn_rows], np.full(agn_rows.size, _AGNOSTIC), p_boxes[agn_rows],
                                    score=p_score[agn_rows], source="proposals table")
    cls_rows = np.flatnonzero(in_frames & known)
    pred = _eval_boxes(p_frame[cls_rows], p_name[cls_rows], p_boxes[cls_rows], score=p_score[cls_rows],
                                source="proposals table")

    gt_eval = gt_all
    if class_range is not None:
        g_in = class_range_mask(gt_all, class_range)
        p_in = class_range_mask(pred, class_range)
        counts["gt_out_of_range"] = int((~g_in).sum())
        counts["proposals_out_of_range"] = int((~p_in).sum())
        gt_eval, pred = gt_all.select(g_in), pred.select(p_in)

    group_of = {c: split.group(c) or "other" for c in CLASSES}
    index = SampleIndex.build(gt_eval, pred, sample_order=frames)
    gt_dist = ego_distance(gt_eval)
    matched_2m = np.zeros(len(gt_eval), dtype=bool)
    classes = []
    for c in CLASSES:
        quality, matched_rows = _class_quality(gt_eval, pred, c, group_of[c], index)
        classes.append(quality)
        matched_2m[matched_rows] = True

    gt_agn = _eval_boxes(gt_eval.sample, np.full(len(gt_eval), _AGNOSTIC), gt_eval.to_boxes(),
                                  source="gt table")
    ar_hits = {k: _agnostic_hits(gt_agn, _top_k_per_frame(pred_agn, k), frames) for k in AR_KS}
    groups = {}
    for g in GROUPS:
        members = [c.name for c in classes if g == "all" or c.group == g]
        in_group = np.isin(gt_eval.name, members)
        groups[g] = _group_quality(g, [c for c in classes if c.name in members], in_group, gt_dist, matched_2m, ar_hits)

    return ProposalReport(
        split={"name": split.name, "seen": list(split.seen), "unseen": list(split.unseen)},
        detector=detector,
        num_frames=len(frames),
        num_gt=len(gt_eval),
        num_proposals=int(agn_rows.size),
        counts=counts,
        settings={
            "center_ths_m": list(CENTER_THS), "iou_ths": list(IOU_THS), "tp_dist_th_m": TP_DIST_TH,
            "min_recall": MIN_RECALL, "min_precision": MIN_PRECISION, "ar_ks": list(AR_KS),
            "ar_iou_ths": list(AR_IOU_THS), "distance_edges_m": list(DISTANCE_EDGES),
            "class_range_m": dict(class_range) if class_range is not None else None,
        },
        classes=classes,
        groups=groups,
        example=_example(gt_all, p_frame, p_name, p_boxes, p_score, p_source, in_frames, frames, example_frame),
    )


# --------------------------------------------------------------------------- per class / group


def _class_quality(
    gt: EvalBoxes, pred: EvalBoxes, c: str, group: str, index: SampleIndex
) -> tuple[ClassQuality, np.ndarray]:
    """Metrics of class ``c`` and the GT rows it matched at :data:`TP_DIST_TH`."""
    m_center = match(gt, pred, c, CENTER_THS, center_distance, index=index)
    iou_dist = tuple(1.0 - t for t in IOU_THS)
    m_iou = match(gt, pred, c, iou_dist, "iou_3d", index=index)
    npos, n_pred = m_center.npos, int(m_center.pred_rows.size)

    def ap(m, t: int) -> float:
        return calc_ap(metric_data_from_matching(m, t, gt, pred), MIN_RECALL, MIN_PRECISION) if npos else math.nan

    t2 = m_center.threshold_index(TP_DIST_TH)
    tp = m_center.gt_rows[t2] >= 0
    p_rows, g_rows = m_center.pred_rows[tp], m_center.gt_rows[t2][tp]
    nan3 = [math.nan] * 3
    if tp.any():
        err = tp_errors(gt, g_rows, pred, p_rows, c)
        dims = np.abs(pred.size[p_rows][:, [1, 0, 2]] - gt.size[g_rows][:, [1, 0, 2]]).mean(axis=0)  # (l, w, h)
        yaw_2pi = float(np.mean(np.abs(angle_diff(gt.yaw[g_rows], pred.yaw[p_rows], 2 * np.pi))))
        yaw_pi = float(np.mean(np.abs(angle_diff(gt.yaw[g_rows], pred.yaw[p_rows], np.pi))))
        trans, scale, size_abs = float(err["trans_err"].mean()), float(err["scale_err"].mean()), dims.tolist()
    else:
        trans = scale = yaw_2pi = yaw_pi = math.nan
        size_abs = nan3
    ap_center = {_key(th): ap(m_center, t) for t, th in enumerate(CENTER_THS)}
    quality = ClassQuality(
        name=c,
        group=group,
        num_gt=npos,
        num_proposals=n_pred,
        ap=float(np.mean(list(ap_center.values()))),
        ap_center=ap_center,
        ap_iou={_key(th): ap(m_iou, t) for t, th in enumerate(IOU_THS)},
        precision=float(tp.sum() / n_pred) if n_pred else (0.0 if npos else math.nan),
        recall=float(tp.sum() / npos) if npos else math.nan,
        num_tp=int(tp.sum()),
        trans_err=trans,
        scale_err=scale,
        size_abs_err=size_abs,
        yaw_err=yaw_2pi,
        yaw_err_pi=yaw_pi,
    )
    return quality, g_rows


def _group_quality(name, members, in_group, gt_dist, matched_2m, ar_hits) -> GroupQuality:
    with_gt = [c for c in members if c.num_gt > 0]

    def mean(values) -> float:
        vals = [v for v in values if not math.isnan(v)]
        return float(np.mean(vals)) if vals else math.nan

    bins = np.digitize(gt_dist[in_group], DISTANCE_EDGES[1:])
    hits = matched_2m[in_group]
    gt_by_bin = np.bincount(bins, minlength=len(DISTANCE_EDGES))
    hit_by_bin = np.bincount(bins, weights=hits, minlength=len(DISTANCE_EDGES))
    n_group = int(in_group.sum())
    ar, ar_by_iou = {}, {}
    for k, hit in ar_hits.items():
        per_th = (hit[:, in_group].sum(axis=1) / n_group).tolist() if n_group else [0.0] * len(AR_IOU_THS)
        ar[str(k)], ar_by_iou[str(k)] = float(np.mean(per_th)), per_th
    return GroupQuality(
        name=name,
        classes=[c.name for c in with_gt],
        num_gt=n_group,
        num_proposals=int(sum(c.num_proposals for c in members)),
        ap=mean([c.ap for c in with_gt]),
        ap_center={k: mean([c.ap_center[k] for c in with_gt]) for k in map(_key, CENTER_THS)},
        ap_iou={k: mean([c.ap_iou[k] for c in with_gt]) for k in map(_key, IOU_THS)},
        precision=mean([c.precision for c in with_gt]),
        recall=mean([c.recall for c in with_gt]),
        trans_err=mean([c.trans_err for c in with_gt]),
        scale_err=mean([c.scale_err for c in with_gt]),
        size_abs_err=[mean([c.size_abs_err[i] for c in with_gt]) for i in range(3)],
        yaw_err=mean([c.yaw_err for c in with_gt]),
        yaw_err_pi=mean([c.yaw_err_pi for c in with_gt]),
        ar=ar,
        ar_by_iou=ar_by_iou,
        recall_by_distance=[float(h / n) if n else math.nan for h, n in zip(hit_by_bin, gt_by_bin)],
        gt_by_distance=[int(n) for n in gt_by_bin],
    )


# --------------------------------------------------------------------------- class-agnostic recall


def _top_k_per_frame(pred: EvalBoxes, k: int) -> EvalBoxes:
    """The ``k`` highest-scoring boxes of every frame (ties: earlier row first), row order kept."""
    if len(pred) == 0:
        return pred
    order = np.lexsort((np.arange(len(pred)), -pred.score, pred.sample))
    sample_sorted = pred.sample[order]
    start = np.flatnonzero(np.concatenate([[True], sample_sorted[1:] != sample_sorted[:-1]]))
    rank = np.arange(len(pred)) - np.repeat(start, np.diff(np.append(start, len(pred))))
    keep = np.zeros(len(pred), dtype=bool)
    keep[order[rank < k]] = True
    return pred.select(keep)


def _agnostic_hits(gt_agn: EvalBoxes, pred_agn: EvalBoxes, frames: list[str]) -> np.ndarray:
    """(len(AR_IOU_THS), len(gt)) bool: GT recalled by any proposal at each IoU threshold."""
    hits = np.zeros((len(AR_IOU_THS), len(gt_agn)), dtype=bool)
    ths = tuple(1.0 - t for t in AR_IOU_THS)
    m = match(gt_agn, pred_agn, _AGNOSTIC, ths, "iou_3d", sample_order=frames)
    for t in range(len(ths)):
        rows = m.gt_rows[t]
        hits[t, rows[rows >= 0]] = True
    return hits


# --------------------------------------------------------------------------- table access


def _check_columns(table: pa.Table, required: tuple[str, ...], what: str) -> None:
    missing = [c for c in required if c not in table.column_names]
    if missing:
        raise SchemaError(f"{what} misses columns {missing} (has {table.column_names})", where=what,
                          fix="pass GT rows (frame_id, class_name, x..yaw, num_points) and proposals in "
                              "schemas.PROPOSALS / schemas.LABELS")


def _columns(table: pa.Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    frame = np.asarray(table.column("frame_id").to_pylist(), dtype=object).astype(str)
    name = np.asarray(table.column("class_name").to_pylist(), dtype=object).astype(str)
    return frame, name, box_array(table)


def _sources(table: pa.Table) -> np.ndarray:
    for col in ("method", "source"):
        if col in table.column_names:
            return np.asarray(table.column(col).to_pylist(), dtype=object).astype(str)
    return np.full(table.num_rows, "proposals")


def _example(gt_all, p_frame, p_name, p_boxes, p_score, p_source, in_frames, frames, chosen) -> ExampleFrame | None:
    if not frames:
        return None
    if chosen is None:
        per_frame = {f: 0 for f in frames}
        for s in gt_all.sample.tolist():
            per_frame[s] += 1
        chosen = max(frames, key=lambda f: per_frame[f])  # first of the most crowded
    g = gt_all.sample == chosen
    rows = np.flatnonzero(in_frames & (p_frame == chosen))
    rows = rows[np.argsort(-p_score[rows], kind="stable")[:EXAMPLE_MAX_PROPOSALS]]
    return ExampleFrame(
        frame_id=str(chosen),
        gt_boxes=gt_all.to_boxes()[g].tolist(),
        gt_classes=gt_all.name[g].tolist(),
        boxes=p_boxes[rows].tolist(),
        classes=p_name[rows].tolist(),
        sources=p_source[rows].tolist(),
    )


def _eval_boxes(sample, name, boxes, score=None, num_pts=None, source: str = "boxes") -> EvalBoxes:
    """``EvalBoxes.from_boxes`` that also accepts zero rows.

    ``EvalBoxes`` validation cannot reshape zero-row columns (``EvalBoxes.empty()`` raises too),
    so an empty set is the empty selection of one valid placeholder box.
    """
    if len(boxes) == 0:
        one = EvalBoxes.from_boxes(["-"], [_AGNOSTIC], np.array([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]), source=source)
        return one.select(np.zeros(1, dtype=bool))
    return EvalBoxes.from_boxes(sample, name, boxes, score=score, num_pts=num_pts, source=source)


def _key(th: float) -> str:
    return f"{th:g}"
