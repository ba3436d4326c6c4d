"""A literal per-box transcription of the devkit's ``accumulate`` (slow; a cross-check oracle).

This is the devkit's loop shape: boxes as per-sample Python lists, a Python loop over the
sorted predictions and an inner loop over the sample's GT, one ``np.linalg.norm`` per pair.
It exists to cross-check :mod:`labelfactory.eval.matching` on random inputs in the tests and
as the baseline of ``bench/eval.py``; use :func:`labelfactory.eval.nuscenes.accumulate` for
real work.
"""

from __future__ import annotations

from collections import defaultdict
from typing import NamedTuple

import numpy as np

from labelfactory.classes import HALF_TURN_SYMMETRIC
from labelfactory.eval.boxes import EvalBoxes
from labelfactory.eval.constants import RECALL_POINTS
from labelfactory.eval.nuscenes import MetricData, angle_diff, cummean


class _Box(NamedTuple):
    sample: str
    name: str
    translation: tuple
    size: tuple
    yaw: float
    velocity: tuple
    attribute: str
    score: float


def per_sample_lists(boxes: EvalBoxes) -> dict[str, list[_Box]]:
    """Boxes as the devkit holds them: sample id -> list of box records, in row order."""
    out: dict[str, list[_Box]] = defaultdict(list)
    for i in range(len(boxes)):
        out[str(boxes.sample[i])].append(
            _Box(str(boxes.sample[i]), str(boxes.name[i]), tuple(boxes.translation[i].tolist()),
                 tuple(boxes.size[i].tolist()), float(boxes.yaw[i]), tuple(boxes.velocity[i].tolist()),
                 str(boxes.attribute[i]), float(boxes.score[i]))
        )
    return out


def reference_accumulate(
    gt: EvalBoxes | dict[str, list[_Box]], pred: EvalBoxes | dict[str, list[_Box]], class_name: str, dist_th: float
) -> MetricData:
    """Devkit ``accumulate(gt, pred, class_name, center_distance, dist_th)``, box by box.

    ``gt`` / ``pred``: :class:`EvalBoxes` or the :func:`per_sample_lists` of them (convert once
    when calling many times, as the devkit holds its boxes that way).
    """
    gt_boxes = per_sample_lists(gt) if isinstance(gt, EvalBoxes) else gt
    pred_boxes = per_sample_lists(pred) if isinstance(pred, EvalBoxes) else pred
    npos = len([1 for boxes in gt_boxes.values() for b in boxes if b.name == class_name])
    if npos == 0:
        return MetricData.no_predictions()
    plist = [b for boxes in pred_boxes.values() for b in boxes if b.name == class_name]
    confs = [b.score for b in plist]
    sortind = [i for (v, i) in sorted((v, i) for (i, v) in enumerate(confs))][::-1]

    tp, fp, conf = [], [], []
    errs: dict[str, list[float]] = {k: [] for k in ("trans_err", "vel_err", "scale_err", "orient_err", "attr_err")}
    match_conf: list[float] = []
    taken = set()
    period = np.pi if class_name in HALF_TURN_SYMMETRIC else 2 * np.pi
    for ind in sortind:
        p = plist[ind]
        min_dist, match_idx = np.inf, None
        for gt_idx, g in enumerate(gt_boxes.get(p.sample, [])):
            if g.name == class_name and (p.sample, gt_idx) not in taken:
                d = np.linalg.norm(np.array(p.translation[:2]) - np.array(g.translation[:2]))
                if d < min_dist:
                    min_dist, match_idx = d, gt_idx
        if min_dist < dist_th:
            taken.add((p.sample, match_idx))
            g = gt_boxes[p.sample][match_idx]
            tp.append(1)
            fp.append(0)
            errs["trans_err"].append(np.linalg.norm(np.array(p.translation[:2]) - np.array(g.translation[:2])))
            errs["vel_err"].append(np.linalg.norm(np.array(p.velocity) - np.array(g.velocity)))
            sa, sr = np.array(g.size), np.array(p.size)
            inter = np.prod(np.minimum(sa, sr))
            errs["scale_err"].append(1 - inter / (np.prod(sa) + np.prod(sr) - inter))
            errs["orient_err"].append(abs(float(angle_diff(g.yaw, p.yaw, period))))
            errs["attr_err"].append(1 - (np.nan if g.attribute == "" else float(g.attribute == p.attribute)))
            match_conf.append(p.score)
        else:
            tp.append(0)
            fp.append(1)
        conf.append(p.score)
    if not match_conf:
        return MetricData.no_predictions()

    tp_c = np.cumsum(tp).astype(float)
    fp_c = np.cumsum(fp).astype(float)
    prec = tp_c / (fp_c + tp_c)
    rec = tp_c / float(npos)
    rec_interp = np.linspace(0, 1, RECALL_POINTS)
    prec_i = np.interp(rec_interp, rec, prec, right=0)
    conf_i = np.interp(rec_interp, rec, np.array(conf), right=0)
    curves = {k: np.interp(conf_i[::-1], match_conf[::-1], cummean(np.array(v))[::-1])[::-1] for k, v in errs.items()}
    return MetricData(recall=rec_interp, precision=prec_i, confidence=conf_i, **curves)
