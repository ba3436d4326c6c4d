"""What a track adds, drops and how confident its boxes are.

* **Recall**: a frame inside a confirmed track's lifetime without a box of the track gets the
  track's interpolated box when the frame has at least ``min_points`` LiDAR returns in it (the
  bottom ``ground_clearance`` metres of the box left out, so ground returns do not count) and the
  box overlaps no other box of the frame (BEV IoU above ``max_overlap``).
* **Flicker**: a track seen in one frame only with a score below ``flicker_score`` is dropped.
* **Track score**: every box of a track gets the track's evidence, the mean observed score times
  ``min(1, observations / full_support)``; an added box gets that times ``added_factor``.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from labelfactory.config import Section
from labelfactory.geometry.boxes import count_points_in_boxes


class RecallConfig(Section):
    """Knobs of recall, flicker and track scores (see the module doc)."""

    #: give a confirmed track's box to frames of its lifetime where it has none (with LiDAR support).
    fill_gaps: bool = True
    #: LiDAR returns an added box needs (its bottom ground_clearance left out).
    min_points: int = Field(default=1, ge=1)
    #: bottom of the box, metres, whose returns do not count as support (ground returns).
    ground_clearance: float = Field(default=0.15, ge=0.0)
    #: an added box may overlap no other box of the frame above this BEV IoU.
    max_overlap: float = Field(default=0.1, ge=0.0, le=1.0)
    #: a track seen in one frame only with a score below this is dropped.
    flicker_score: float = Field(default=0.3, ge=0.0, le=1.0)
    #: replace every box's score by its track's score (mean score x min(1, observations / full_support)).
    rescore: bool = True
    #: observations a track needs for a full track score.
    full_support: int = Field(default=3, ge=1)
    #: an added box's score is the track's score times this.
    added_factor: float = Field(default=0.8, gt=0.0, le=1.0)


def lidar_support(points: np.ndarray, boxes: np.ndarray, ground_clearance: float) -> np.ndarray:
    """LiDAR returns (N,) inside each LiDAR-frame box (N, 7) above its bottom ``ground_clearance`` m."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7).copy()
    cut = np.minimum(ground_clearance, b[:, 5] / 2.0)
    b[:, 2] += cut / 2.0
    b[:, 5] -= cut
    return count_points_in_boxes(points, b)


def is_flicker(scores: np.ndarray, cfg: RecallConfig) -> bool:
    """A track of one observation with a low score."""
    return len(scores) == 1 and float(scores[0]) < cfg.flicker_score


def track_score(scores: np.ndarray, cfg: RecallConfig) -> float:
    """The track's evidence in [0, 1] from its observed scores (n,)."""
    return float(np.mean(scores)) * min(1.0, len(scores) / cfg.full_support)
