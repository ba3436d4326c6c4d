"""One track's boxes refined over its lifetime (global frame, box convention of
:mod:`labelfactory.geometry.boxes`).

* **Size**: a rigid object has one size: the weighted median of the observed ``l, w, h``, each
  observation weighted by ``score * (1 + LiDAR points in the box)``.
* **Motion**: the centres are RTS-smoothed with the constant-velocity filter over every frame of
  the lifetime (gap frames get interpolated states). A track is *moving* when its mean speed
  (net smoothed displacement / duration) exceeds ``speed_threshold`` (m/s) and the displacement
  exceeds the object's length: the centre of a parked object's boxes drifts as different parts of
  it come into view, but never by more than its own length.
* **Moving track**: centre = smoothed centre; heading = direction of the smoothed velocity in
  frames faster than ``speed_threshold``, else that of the nearest such frame, front/back from
  the motion (:func:`motion_heading`: a reversing vehicle keeps its front); velocity = the
  smoothed velocity.
* **Static track**: one world-frame box for every frame: weighted median centre, axis = weighted
  circular mean of the observed yaws modulo pi, pointing along the weighted majority of the
  observed headings; velocity 0.
* The bottom of the box (``z - h / 2``) follows the observations (weighted median for static
  tracks, interpolated for moving ones), so a changed height keeps the box on the ground.
* **Height from the returns**: the LiDAR returns above the box's footprint, gathered over every
  observed frame, bound the object's height from below (size priors are often too low, e.g. cones):
  the height becomes the ``top_percentile`` of the returns' heights above the bottom when that is
  higher (:func:`height_from_returns`; returns up to ``headroom`` m above the box count).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from labelfactory.config import Section
from labelfactory.geometry.boxes import normalize_yaw
from labelfactory.tracking.kalman import MotionModel, smooth


class RefinementConfig(Section):
    """``speed_threshold`` (m/s): above it a track or frame counts as moving."""

    speed_threshold: float = Field(default=1.0, ge=0.0)
    #: raise a track's box height to the top_percentile of the returns above its footprint when higher.
    refit_height: bool = True
    #: returns up to this far above the box count for that height, metres.
    headroom: float = Field(default=1.0, ge=0.0)
    #: returns (over all observed frames) the height refit needs; fewer keep the height.
    min_returns: int = Field(default=10, ge=1)
    #: the percentile of the returns' heights above the box bottom taken as the height.
    top_percentile: float = Field(default=98.0, gt=0.0, le=100.0)


@dataclass(frozen=True)
class TrackFit:
    """Refined boxes of one track at every frame ``frames`` (T,) of its lifetime: ``boxes`` (T, 7)
    global frame, ``velocity`` (T, 2) m/s global frame, ``moving`` whether the track moves."""

    frames: np.ndarray
    boxes: np.ndarray
    velocity: np.ndarray
    moving: bool


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The smallest value whose cumulative weight reaches half the total (weights > 0)."""
    order = np.argsort(values, kind="stable")
    v, w = np.asarray(values, dtype=np.float64)[order], np.asarray(weights, dtype=np.float64)[order]
    cum = np.cumsum(w)
    return float(v[np.searchsorted(cum, 0.5 * cum[-1])])


def static_heading(yaws: np.ndarray, weights: np.ndarray) -> float:
    """Axis of ``yaws`` (weighted circular mean modulo pi), pointing along the weighted majority."""
    axis = 0.5 * np.arctan2(np.sum(weights * np.sin(2 * yaws)), np.sum(weights * np.cos(2 * yaws)))
    along = np.sum(weights * (np.cos(yaws - axis) >= 0))
    return float(normalize_yaw(axis if along >= 0.5 * np.sum(weights) else axis + np.pi))


def motion_heading(velocity: np.ndarray, threshold: float) -> np.ndarray | None:
    """Heading (T,) rad of a rigid object from its velocity (T, 2) m/s; None when no frame is faster
    than ``threshold``.

    Each fast frame's travel direction gives the heading modulo pi (slow frames take the nearest
    fast one's). Front/back per frame: the sequence that turns least between frames (a vehicle does
    not turn half round between two frames, so a reversal of travel is reversing, not turning),
    oriented so that the object drives forward in most of its travel (speed-weighted).
    """
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    fast = np.flatnonzero(speed > threshold)
    if not len(fast):
        return None
    nearest = fast[np.abs(np.arange(len(velocity))[:, None] - fast[None, :]).argmin(axis=1)]
    travel = np.arctan2(velocity[nearest, 1], velocity[nearest, 0])
    heading = _least_turning(travel)
    forward = np.sum(speed * (np.cos(heading - travel) > 0))
    return heading if forward >= 0.5 * np.sum(speed) else heading + np.pi


def _least_turning(axis: np.ndarray) -> np.ndarray:
    """Per frame ``axis[k]`` or ``axis[k] + pi``: the choice with the least total turning (Viterbi
    over the two orientations, starting from ``axis[0]``)."""
    n = len(axis)
    options = np.stack([axis, axis + np.pi], axis=1)
    cost = np.array([0.0, np.pi])
    back = np.zeros((n, 2), dtype=np.int64)
    for k in range(1, n):
        turn = np.abs(normalize_yaw(options[k][None, :] - options[k - 1][:, None]))  # [prev, cur]
        total = cost[:, None] + turn
        back[k] = total.argmin(axis=0)
        cost = total.min(axis=0)
    choice = np.zeros(n, dtype=np.int64)
    choice[-1] = int(cost.argmin())
    for k in range(n - 1, 0, -1):
        choice[k - 1] = back[k, choice[k]]
    return options[np.arange(n), choice]


def height_from_returns(heights: np.ndarray, height: float, cfg: RefinementConfig) -> float:
    """The track's height given the heights (m above the box bottom) of the returns over its
    footprint: raised to their ``top_percentile`` when enough returns reach higher, else kept."""
    if not cfg.refit_height or len(heights) < cfg.min_returns:
        return height
    return max(height, float(np.percentile(heights, cfg.top_percentile)))


def fit_track(times: np.ndarray, frames: np.ndarray, boxes: np.ndarray, weights: np.ndarray, model: MotionModel,
              cfg: RefinementConfig) -> TrackFit:
    """Refine one track observed at ``frames`` (n,) increasing frame indices into ``times`` (F,) s,
    with global ``boxes`` (n, 7) and ``weights`` (n,) > 0 (see the module doc)."""
    span = np.arange(frames[0], frames[-1] + 1)
    slot = {int(k): i for i, k in enumerate(frames)}
    centres = [boxes[slot[int(k)], :2] if int(k) in slot else None for k in span]
    states, _ = smooth(model, times[span], centres)
    size = np.array([weighted_median(boxes[:, c], weights) for c in (3, 4, 5)])
    bottoms = boxes[:, 2] - boxes[:, 5] / 2.0
    duration = float(times[span[-1]] - times[span[0]])
    travel = float(np.hypot(*(states[-1, :2] - states[0, :2])))
    heading = motion_heading(states[:, 2:], cfg.speed_threshold)
    moving = duration > 0 and travel / duration > cfg.speed_threshold and travel > size[0] and heading is not None
    out = np.zeros((len(span), 7))
    out[:, 3:6] = size
    if moving:
        out[:, :2] = states[:, :2]
        out[:, 2] = np.interp(span, frames, bottoms) + size[2] / 2.0
        out[:, 6] = heading
        velocity = states[:, 2:].copy()
    else:
        out[:, 0] = weighted_median(boxes[:, 0], weights)
        out[:, 1] = weighted_median(boxes[:, 1], weights)
        out[:, 2] = weighted_median(bottoms, weights) + size[2] / 2.0
        out[:, 6] = static_heading(boxes[:, 6], weights)
        velocity = np.zeros((len(span), 2))
    out[:, 6] = normalize_yaw(out[:, 6])
    return TrackFit(frames=span, boxes=out, velocity=velocity, moving=bool(moving))
