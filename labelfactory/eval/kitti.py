"""KITTI 3D and BEV average precision (AP_R40), as ``kitti_object_eval_python`` computes it.

The reference is the Python port of the KITTI object devkit that OpenPCDet and mmdetection3d
ship (``eval.py`` of second.pytorch); every rule below is that file's:

* Classes and IoU thresholds: ``Car`` 0.7, ``Pedestrian`` 0.5, ``Cyclist`` 0.5 (3D and BEV).
  A detection's class is its KITTI type (:data:`labelfactory.eval.kitti_labels.KITTI_EXPORT_TYPES`:
  car -> Car, pedestrian -> Pedestrian, bicycle -> Cyclist).
* Difficulty from the GT label fields: a GT box counts for ``easy`` when its 2D box is more than
  40 px high (``y2 - y1 > 40``), ``occluded <= 0`` and ``truncated <= 0.15``; ``moderate``: > 25 px,
  occluded <= 1, truncated <= 0.3; ``hard``: > 25 px, occluded <= 2, truncated <= 0.5. A GT box of
  the class that fails them, and one of the neighbouring class (``Van`` for Car,
  ``Person_sitting`` for Pedestrian), is *ignored*: a detection on it is neither TP nor FP.
  Other types (``DontCare``, ``Misc``, ``Truck``, ...) take no part. A detection whose 2D box is
  less than the difficulty's height (40 / 25 / 25 px) is ignored too. (The port uses DontCare
  regions only for the 2D bbox metric, which is not computed here.)
* Matching per image and GT box in file order: the highest-overlap unassigned detection with
  IoU > threshold (a non-ignored one first); recall thresholds from the TP scores
  (41 sample points), precision interpolated as the running maximum from the right, and
  ``AP_R40 = 100 * mean(precision[1:41])``.
* IoU: rotated 3D IoU (BEV area times height overlap) and rotated BEV IoU of
  :mod:`labelfactory.geometry.iou`, computed in the label (rectified camera) frame: the BEV plane
  is camera ``x, z``, the height axis camera ``y``, as the port does.

APs are in [0, 100]; NaN for a class and difficulty without a single counted GT box.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from labelfactory.data.kitti import KITTI_CAMERA, read_calib
from labelfactory.data.rows import frame_from_row
from labelfactory.errors import DataError
from labelfactory.eval.kitti_labels import KittiLabels, boxes_to_kitti, kitti_to_boxes, parse_kitti_labels
from labelfactory.geometry.iou import bev_iou, iou_3d
from labelfactory.schemas.codecs import read_boxes

KITTI_CLASSES: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")
#: IoU a detection must exceed (strictly) to match, per class (3D and BEV alike).
MIN_OVERLAP: dict[str, float] = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
#: GT types ignored (neither TP nor FN) when evaluating a class.
NEIGHBOUR_TYPE: dict[str, str] = {"Car": "Van", "Pedestrian": "Person_sitting"}
DIFFICULTIES: tuple[str, ...] = ("easy", "moderate", "hard")
MIN_HEIGHT = (40.0, 25.0, 25.0)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
METRICS: tuple[str, ...] = ("3d", "bev")
#: recall sample points of AP_R40 (the first, recall 0, is left out of the mean).
N_SAMPLE_PTS = 41
#: a z-up frame (x forward, y left, z up) -> the rectified camera frame (x right, y down, z forward):
#: ``kitti_to_boxes(labels, UP_TO_RECT)`` gives the label boxes in the box convention in that z-up
#: frame, so the package's IoUs apply unchanged.
UP_TO_RECT = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])


@dataclass(frozen=True)
class KittiMetrics:
    """``ap[metric][class][difficulty]``: AP_R40 in [0, 100] (NaN: no GT counted);
    ``num_gt[class][difficulty]``: GT boxes counted (not ignored)."""

    ap: dict[str, dict[str, dict[str, float]]]
    num_gt: dict[str, dict[str, int]]


def _boxes(labels: KittiLabels, keep: np.ndarray) -> np.ndarray:
    return kitti_to_boxes(labels.select(keep), UP_TO_RECT)


def _overlaps(gt: KittiLabels, dt: KittiLabels, metric: str) -> np.ndarray:
    """(num_dt, num_gt) IoUs; 0 for GT rows without a 3D box (DontCare: sizes -1)."""
    out = np.zeros((len(dt), len(gt)))
    has_box = np.all(gt.hwl > 0, axis=1)
    if len(dt) and has_box.any():
        iou = iou_3d if metric == "3d" else bev_iou
        out[:, has_box] = iou(_boxes(dt, np.ones(len(dt), dtype=bool)), _boxes(gt, has_box))
    return out


def _clean(gt: KittiLabels, dt: KittiLabels, cls: str, difficulty: int) -> tuple[np.ndarray, np.ndarray, int]:
    """``ignored_gt`` (G,), ``ignored_dt`` (D,) in {0 counted, 1 ignored, -1 other class} and the
    number of counted GT boxes (the port's ``clean_data``)."""
    name, neighbour = cls.lower(), NEIGHBOUR_TYPE.get(cls, "").lower()
    gt_type = np.char.lower(gt.kitti_type.astype(str))
    valid = np.where(gt_type == name, 1, np.where((gt_type == neighbour) & (neighbour != ""), 0, -1))
    height = gt.bbox[:, 3] - gt.bbox[:, 1]
    hard = ((gt.occluded > MAX_OCCLUSION[difficulty]) | (gt.truncated > MAX_TRUNCATION[difficulty])
            | (height <= MIN_HEIGHT[difficulty]))
    ignored_gt = np.where((valid == 1) & ~hard, 0, np.where((valid == 0) | ((valid == 1) & hard), 1, -1))
    dt_height = np.abs(dt.bbox[:, 3] - dt.bbox[:, 1])
    dt_type = np.char.lower(dt.kitti_type.astype(str))
    ignored_dt = np.where(dt_height < MIN_HEIGHT[difficulty], 1, np.where(dt_type == name, 0, -1))
    return ignored_gt, ignored_dt, int(np.sum(ignored_gt == 0))


@dataclass(frozen=True)
class _Image:
    """One image for one class, difficulty and IoU threshold: ``scores`` / ``ignored_dt`` (D,) as
    lists, and per GT box that takes part (``ignored_gt`` 0 or 1) and has a detection of IoU above
    the threshold, ``(ignored_gt, [(detection, IoU), ...])`` in file order. A GT box without such a
    detection can only be a miss, which precision does not read."""

    scores: list[float]
    ignored_dt: list[int]
    gts: list[tuple[int, list[tuple[int, float]]]]


def _image(overlaps: np.ndarray, scores: np.ndarray, ignored_gt: np.ndarray, ignored_dt: np.ndarray,
           min_overlap: float) -> _Image:
    live = (overlaps > min_overlap) & (ignored_dt != -1)[:, None]
    gts = [(int(ignored_gt[i]), [(int(j), float(overlaps[j, i])) for j in np.flatnonzero(live[:, i])])
           for i in np.flatnonzero((ignored_gt != -1) & live.any(axis=0))]
    return _Image(scores.tolist(), ignored_dt.tolist(), gts)


def _statistics(image: _Image, thresh: float = 0.0, compute_fp: bool = False) -> tuple[int, int, list[float]]:
    """TPs, detections assigned to a GT box (TP or ignored) that count as FP otherwise, and the TP
    scores of one image: the port's ``compute_statistics_jit`` on the candidate pairs only."""
    no_detection = -10000000.0
    scores, ignored_dt = image.scores, image.ignored_dt
    assigned = [False] * len(scores)
    below = [s < thresh for s in scores] if compute_fp else assigned
    tp = assigned_counted = 0
    tp_scores: list[float] = []
    for ignored_gt, candidates in image.gts:
        det, best, max_overlap, on_ignored = -1, no_detection, 0.0, False
        for j, overlap in candidates:
            if assigned[j] or below[j]:
                continue
            if not compute_fp:
                if scores[j] > best:
                    det, best = j, scores[j]
            elif (overlap > max_overlap or on_ignored) and ignored_dt[j] == 0:
                max_overlap, det, best, on_ignored = overlap, j, 1.0, False
            elif best == no_detection and ignored_dt[j] == 1:
                det, best, on_ignored = j, 1.0, True
        if best == no_detection:
            continue
        assigned[det] = True
        assigned_counted += ignored_dt[det] == 0
        if ignored_gt == 0 and ignored_dt[det] == 0:
            tp += 1
            tp_scores.append(scores[det])
    return tp, assigned_counted, tp_scores


def _thresholds(scores: list[float], num_gt: int) -> list[float]:
    """Score thresholds at the 41 recall sample points (the port's ``get_thresholds``)."""
    ordered = sorted(scores, reverse=True)
    current, out = 0.0, []
    for i, score in enumerate(ordered):
        left = (i + 1) / num_gt
        right = (i + 2) / num_gt if i < len(ordered) - 1 else left
        if (right - current) < (current - left) and i < len(ordered) - 1:
            continue
        out.append(score)
        current += 1.0 / (N_SAMPLE_PTS - 1.0)
    return out


def _average_precision(images: list[_Image], counted_scores: np.ndarray, num_gt: int) -> float:
    """AP_R40 over ``images`` of one class and difficulty; ``counted_scores``: the scores of every
    counted detection (``ignored_dt`` 0), whose unassigned part above a threshold are its FPs."""
    if num_gt == 0:
        return float("nan")
    thresholds = _thresholds([s for image in images for s in _statistics(image)[2]], num_gt)
    precision = np.zeros(N_SAMPLE_PTS)
    for k, t in enumerate(thresholds):
        tp = assigned = 0
        for image in images:
            a, b, _ = _statistics(image, thresh=t, compute_fp=True)
            tp, assigned = tp + a, assigned + b
        fp = int(np.count_nonzero(counted_scores >= t)) - assigned
        precision[k] = tp / (tp + fp)
    for k in range(len(thresholds)):
        precision[k] = precision[k:].max()
    return float(precision[1:].sum() / (N_SAMPLE_PTS - 1) * 100.0)


def evaluate_kitti(gt: Sequence[KittiLabels], dt: Sequence[KittiLabels],
                   classes: Sequence[str] = KITTI_CLASSES) -> KittiMetrics:
    """AP_R40 (3D and BEV, easy / moderate / hard) of detections ``dt[k]`` (with scores) against
    the label file ``gt[k]`` of the same image, both in the label frame (see the module docstring)."""
    if len(gt) != len(dt):
        raise DataError(f"{len(gt)} GT label sets but {len(dt)} detection sets", where="KITTI evaluation",
                        fix="pass one GT and one detection set per image, in the same order")
    for k, d in enumerate(dt):
        if len(d) and not np.all(np.isfinite(d.score)):
            raise DataError(f"image {k}: detections without a score", where="KITTI evaluation",
                            fix="write the score column (16th field) of every detection")
    unknown = sorted(set(classes) - set(MIN_OVERLAP))
    if unknown:
        raise DataError(f"no KITTI IoU threshold for {unknown}", where="KITTI evaluation", fix=f"use {KITTI_CLASSES}")
    ap: dict[str, dict[str, dict[str, float]]] = {m: {c: {} for c in classes} for m in METRICS}
    num_gt: dict[str, dict[str, int]] = {c: {} for c in classes}
    for metric in METRICS:
        overlaps = [_overlaps(g, d, metric) for g, d in zip(gt, dt)]
        for cls in classes:
            for di, diff in enumerate(DIFFICULTIES):
                images, counted, total = [], [], 0
                for g, d, ov in zip(gt, dt, overlaps):
                    ignored_gt, ignored_dt, n = _clean(g, d, cls, di)
                    images.append(_image(ov, d.score, ignored_gt, ignored_dt, MIN_OVERLAP[cls]))
                    counted.append(d.score[ignored_dt == 0])
                    total += n
                num_gt[cls][diff] = total
                ap[metric][cls][diff] = _average_precision(images, np.concatenate(counted), total)
    return KittiMetrics(ap, num_gt)


def kitti_table(metrics: KittiMetrics) -> str:
    """Markdown table: one row per class and metric, AP_R40 per difficulty ('-' where NaN)."""
    lines = ["| class | metric | IoU | easy | moderate | hard | GT (moderate) |", "|---|---|---|---|---|---|---|"]
    for cls in metrics.num_gt:
        for metric in METRICS:
            cells = ["-" if np.isnan(v) else f"{v:.2f}" for v in (metrics.ap[metric][cls][d] for d in DIFFICULTIES)]
            lines.append(f"| {cls} | {metric.upper()} AP_R40 | {MIN_OVERLAP[cls]} | {' | '.join(cells)} | "
                         f"{metrics.num_gt[cls]['moderate']} |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- a KITTI run


class KittiFiles:
    """The ``label_2`` and ``calib`` files of the frames of a ``kind = "kitti"`` dataset config."""

    def __init__(self, dataset_cfg):
        from labelfactory.data.adapters import make_adapter

        self.root = Path(make_adapter(dataset_cfg).root)

    def label_path(self, frame_id: str) -> Path:
        return self.root / "label_2" / f"{frame_id}.txt"

    def calib_path(self, frame_id: str) -> Path:
        return self.root / "calib" / f"{frame_id}.txt"

    def label_lines(self, frame_id: str) -> list[str]:
        """The label file's lines as they are (``<frame>:<k>`` GT ids index them)."""
        path = self.label_path(frame_id)
        try:
            return path.read_text().splitlines()
        except FileNotFoundError:
            raise DataError("label file not found", where=path,
                            fix="copy label_2/ completely: KITTI scoring and the GT rows of a KITTI export read it") from None

    def labels(self, frame_id: str) -> KittiLabels:
        return parse_kitti_labels("\n".join(self.label_lines(frame_id)), where=str(self.label_path(frame_id)))

    def lidar2rect(self, frame_id: str) -> np.ndarray:
        """(4, 4) LiDAR -> label frame (``R0_rect @ Tr_velo_to_cam``) of the frame's calibration."""
        return np.linalg.inv(read_calib(self.calib_path(frame_id)).rect2lidar)


def kitti_files(config) -> KittiFiles | None:
    """The KITTI files of the run's dataset; None when the dataset is not ``kind = "kitti"``."""
    return KittiFiles(config.dataset) if config.dataset.kind == "kitti" else None


def eval_kitti_run(config, frames_tbl: pa.Table, pred: pa.Table, frames: list[str] | None = None) -> KittiMetrics | None:
    """KITTI AP of the ``labels``/``proposals`` rows ``pred`` against the label files of the
    ingest frames (restricted to ``frames``); None when the run's dataset is not KITTI. Predicted
    boxes go to the label frame with the frame's calibration, their 2D boxes are their projection
    into ``CAM2`` (clipped to the image; a box outside the image has height 0, so it is ignored)."""
    files = kitti_files(config)
    if files is None:
        return None
    wanted = None if frames is None else set(frames)
    boxes = read_boxes(pred, where="KITTI evaluation") if pred.num_rows else None
    gt, dt = [], []
    for row in frames_tbl.to_pylist():
        frame = frame_from_row(row)
        if wanted is not None and frame.frame_id not in wanted:
            continue
        b = boxes[boxes.frame_ids == frame.frame_id] if boxes is not None else None
        labels, _ = boxes_to_kitti(b.boxes if b is not None else np.zeros((0, 7)),
                                   b.classes.astype(str) if b is not None else [], frame.camera(KITTI_CAMERA),
                                   files.lidar2rect(frame.frame_id), b.scores if b is not None else np.zeros(0))
        gt.append(files.labels(frame.frame_id))
        dt.append(labels)
    return evaluate_kitti(gt, dt)
