"""What a learning stage may learn from: its training frames, the seen GT and the pseudo labels.

* :func:`is_train_frame`: frames of scenes the holdout does not reserve for validation.
* :func:`seen_gt`: the only GT a learning stage may read (seen classes, with LiDAR support);
  unseen-class GT is dropped before anything looks at it.
* :func:`all_class_gt_reading_unseen`: the one exception, the GT of every split class, unseen
  included, for the oracle (upper-bound) student of the ablation only (``student.labels =
  "all_gt"``); no pseudo-label stage reads it.
* :func:`pseudo_labels`: the unseen-class boxes of a proposal source that stand in for the
  missing unseen-class GT.
* :func:`training_targets`: seen GT + pseudo labels as one target set with their velocities
  (GT velocity; a pseudo label's where its source gives one, e.g. the track stage's final pool).

Boxes follow the convention of :mod:`labelfactory.geometry.boxes`; velocities are ``(vx, vy)`` m/s
in the frame's lidar frame, NaN where unknown (a target without velocity is not supervised there).
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import pyarrow as pa

from labelfactory.boxes import Boxes
from labelfactory.classes import Split
from labelfactory.config import HoldoutSection
from labelfactory.data.frame import Frame, GTBoxes
from labelfactory.geometry.iou import bev_iou


def is_train_frame(frame: Frame, holdout: HoldoutSection) -> bool:
    """Training frames are those of scenes the holdout does not reserve for validation."""
    return not holdout.is_val(frame.scene_id)


def tables_by_frame(rows: Iterable[tuple[Frame, pa.Table]], frame_ids: set[str]) -> dict[str, pa.Table]:
    """``frame_id -> table`` for the frames in ``frame_ids`` of a ``FitContext.read`` stream."""
    return {frame.frame_id: tbl for frame, tbl in rows if frame.frame_id in frame_ids}


def seen_gt(frame: Frame, split: Split, min_points: int = 1) -> GTBoxes:
    """The frame's seen-class GT with at least ``min_points`` LiDAR points: all the GT that a
    learning stage may read (unseen-class GT is dropped before anything looks at it)."""
    gt = frame.gt
    keep = split.seen_mask(gt.classes) & (gt.num_points >= min_points)
    return gt.select(keep)


def all_class_gt_reading_unseen(frame: Frame, split: Split, min_points: int = 1) -> GTBoxes:
    """The frame's GT of every class of ``split`` (seen *and unseen*) with at least ``min_points``
    LiDAR points: the oracle's training labels, the explicit exception to :func:`seen_gt`'s rule.

    Only ``student.labels = "all_gt"`` (the ablation's upper-bound row) calls it, so that
    ``AP_unseen(variant) / AP_unseen(oracle)`` measures how far pseudo labels go; a result trained
    on it is not open-world."""
    gt = frame.gt
    keep = (split.seen_mask(gt.classes) | split.unseen_mask(gt.classes)) & (gt.num_points >= min_points)
    return gt.select(keep)


def pseudo_labels(candidates: Boxes, split: Split, min_score: float, seen_boxes: np.ndarray,
                  max_seen_overlap: float = 0.1) -> Boxes:
    """Unseen-class ``candidates`` (fields ``classes``, ``scores``) scoring at least ``min_score``
    whose BEV IoU with every seen GT box (``seen_boxes`` (G, 7)) is at most ``max_seen_overlap``
    (those regions are labelled)."""
    keep = split.unseen_mask(candidates.classes) & (candidates.scores >= min_score)
    out = candidates[keep]
    if len(out) and len(seen_boxes):
        out = out[bev_iou(out.boxes, seen_boxes).max(axis=1) <= max_seen_overlap]
    return out


def label_velocity(labels: Boxes) -> np.ndarray:
    """``(N, 2)`` m/s of ``labels``: their ``velocity`` field (NaN rows where unknown), all NaN when
    the source carries none (proposals: GBS)."""
    if labels.has("velocity"):
        return np.asarray(labels.velocity, dtype=np.float64).reshape(len(labels), 2)
    return np.full((len(labels), 2), np.nan)


def training_targets(gt: GTBoxes, pseudo: Boxes) -> tuple[np.ndarray, list[str], np.ndarray]:
    """One frame's training targets: ``boxes`` (G + P, 7), class names (G + P,) and ``velocity``
    (G + P, 2) m/s, seen ``gt`` first (its GT velocity), then the ``pseudo`` labels (field
    ``classes``) with :func:`label_velocity`."""
    return (np.concatenate([gt.boxes, pseudo.boxes]).reshape(-1, 7),
            [*map(str, gt.classes), *map(str, pseudo.classes)],
            np.concatenate([gt.velocity, label_velocity(pseudo)]).reshape(-1, 2))
