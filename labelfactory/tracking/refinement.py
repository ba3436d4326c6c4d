"""One track's boxes refined over its lifetime (global frame, box convention of
:mod:`labelfactory.geometry.boxes`).

* **Size**: a rigid object has one size: the weighted median of the observed ``l, w, h``, each
  observation weighted by ``score * (1 + LiDAR points in the box)``; then the footprint shrinks to
  the extent of the returns pooled over the track's frames where a face spanning that axis was
  seen (:func:`footprint_from_returns`: the observed boxes carry their class's size prior, which
  no median of them can correct); a track of one box takes the footprint of its own returns.
* **Motion**: the centres are RTS-smoothed with the constant-velocity filter over every frame of
  the lifetime (gap frames get interpolated states); each centre's noise is ``meas_std`` times
  :func:`centre_noise` of its score (a weak box, e.g. a low-score teacher detection, moves the
  trajectory less). A track is *moving* when its mean speed (net smoothed displacement /
  duration) exceeds ``speed_threshold`` (m/s) and the displacement exceeds ``static_drift`` times
  the object's length: the centre of a parked object's boxes drifts as different parts of it come
  into view, by a fraction of its length (a short track of a fast long vehicle travels less than
  its length).
* **Two boxes**: a track of two boxes has one centre difference, which cannot tell one moving
  object from two objects the association gate joined (e.g. a confident box and a weak one 20 m
  away a second later). Such a track moves only when its travel runs along the axis of each of
  its elongated boxes (within ``axis_tolerance``, modulo pi; a vehicle drives along its axis, and
  a box whose length is below ``elongated`` times its width has no axis to check). Otherwise its
  motion is undetermined: :func:`fit_track` returns None and the track keeps its boxes, without a
  velocity.
* **Moving track**: the centres off the line through their neighbours (:func:`off_track`: a
  duplicate box or a neighbour's box that joined the track) are left out and the rest smoothed
  again (:func:`robust_smooth`); centre = smoothed centre; heading = direction of the smoothed
  velocity in frames faster than ``speed_threshold``, else that of the nearest such frame,
  front/back from the motion (:func:`motion_heading`: a reversing vehicle keeps its front);
  velocity = the smoothed velocity (every box of the track, its off-line ones included, gets
  the trajectory's centre and velocity).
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
    #: shrink a track's footprint to the extent of the returns in and around its box, pooled over its frames.
    refit_footprint: bool = True
    #: an axis shrinks to the returns' extent only when the extent covers at least this fraction of it.
    footprint_cover: float = Field(default=0.8, gt=0.0, le=1.0)
    #: returns up to this fraction of the box's length (width) outside it count for the footprint's extent.
    footprint_margin: float = Field(default=0.1, ge=0.0)
    #: a track moves only when it travels farther than this fraction of its length (parked boxes drift).
    static_drift: float = Field(default=0.4, ge=0.0)
    #: a box's centre noise is meas_std x sqrt(the track's best score / its score): weak boxes pull less.
    score_noise: bool = True
    #: a box farther than this many noise sigmas from its neighbours' line is not smoothed over (0: never).
    outlier_sigma: float = Field(default=3.0, ge=0.0)
    #: seconds either side of a box whose other boxes' straight line it is checked against.
    outlier_window_s: float = Field(default=1.5, gt=0.0)
    #: a two-box track moves only if its travel is within this angle of each elongated box's axis, rad.
    axis_tolerance: float = Field(default=float(np.pi / 4), gt=0.0, le=float(np.pi / 2))
    #: a box is elongated (has an axis to check) when its length is at least this times its width.
    elongated: float = Field(default=1.5, ge=1.0)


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


def centre_noise(scores: np.ndarray) -> np.ndarray:
    """Factor (n,) >= 1 on ``meas_std`` of each box of a track from its score (n,): sqrt(best / own)."""
    s = np.maximum(np.asarray(scores, dtype=np.float64), 1e-3)
    return np.sqrt(s.max() / s)


def off_track(times: np.ndarray, centres: list[np.ndarray | None], noise: np.ndarray, limit: float,
              window_s: float) -> list[int]:
    """Times k (increasing) whose centre lies farther than ``limit`` x ``noise[k]`` (m) from the
    straight line fitted (weights 1 / noise^2, least squares in time) to the *other* remaining
    centres within ``window_s`` seconds; a time with fewer than three such neighbours is never off
    track. Leaving the centre itself out of its line keeps a gross outlier (a duplicate box, a
    neighbour's box) from hiding itself; taking the worst one out first, then checking again,
    keeps it from bending its neighbours' lines."""
    left = [k for k, c in enumerate(centres) if c is not None]
    off: list[int] = []
    while True:
        worst, excess = None, 1.0
        for k in left:
            near = [j for j in left if j != k and abs(times[j] - times[k]) <= window_s + 1e-9]
            if len(near) < 3:
                continue
            w = np.sqrt(1.0 / noise[near] ** 2)[:, None]
            A = np.stack([np.ones(len(near)), times[near] - times[k]], axis=1) * w
            line_at_k = np.linalg.lstsq(A, np.stack([centres[j] for j in near]) * w, rcond=None)[0][0]
            ratio = float(np.hypot(*(centres[k] - line_at_k))) / (limit * noise[k])
            if ratio > excess:
                worst, excess = k, ratio
        if worst is None:
            return sorted(off)
        off.append(worst)
        left.remove(worst)


def robust_smooth(model: MotionModel, times: np.ndarray, centres: list[np.ndarray | None], noise: np.ndarray,
                  cfg: RefinementConfig) -> np.ndarray:
    """Smoothed states (T, 4) of :func:`~labelfactory.tracking.kalman.smooth` over the centres that are
    not :func:`off_track` (limit ``outlier_sigma`` x ``meas_std``, window ``outlier_window_s``). When
    more than a third of the centres are off track the track is no line at all (a parked object's
    drifting boxes) and every centre is kept; the first kept centre starts the filter."""
    if cfg.outlier_sigma > 0:
        off = set(off_track(times, centres, noise, cfg.outlier_sigma * model.meas_std, cfg.outlier_window_s))
        kept = [None if k in off else c for k, c in enumerate(centres)]
        first = next((k for k, c in enumerate(kept) if c is not None), None)
        if off and 3 * len(off) <= sum(c is not None for c in centres) and first is not None:
            states = np.zeros((len(times), 4))
            states[first:] = smooth(model, times[first:], kept[first:], noise[first:])[0]
            if first:  # before the first kept centre: the trajectory extrapolated back
                dt = times[:first] - times[first]
                states[:first, :2] = states[first, :2] + dt[:, None] * states[first, 2:]
                states[:first, 2:] = states[first, 2:]
            return states
    return smooth(model, times, centres, noise)[0]


def footprint_from_returns(frames_xy: list[np.ndarray], length: float, width: float,
                           cfg: RefinementConfig) -> tuple[float, float]:
    """The track's (length, width) given, per observed frame, the box-local BEV coordinates (P, 2)
    (m, x along the heading) of the returns inside its box grown by ``footprint_margin`` of each axis each side.

    The returns of the frames with at least ``min_returns`` of them are pooled (a rigid object,
    one box frame); along each axis their extent (max - min) is what of the object was seen. A
    truncated observation (part of the object out of view or occluded) only ever adds less, so
    it cannot pull the size down. The box shrinks to the extent (centre kept) when the extent
    covers at least ``footprint_cover`` of the box: a face spanning that axis was seen (a side
    for the length, the front or back for the width); otherwise the axis keeps its size. It
    never grows; the margin keeps a box that sits off its object from cutting the extent short."""
    if not cfg.refit_footprint:
        return length, width
    pooled = [xy for xy in frames_xy if len(xy) >= cfg.min_returns]
    if not pooled:
        return length, width
    xy = np.concatenate(pooled)
    extent = xy.max(axis=0) - xy.min(axis=0)
    size = np.array([length, width])
    covered = extent >= cfg.footprint_cover * size
    out = np.where(covered, np.minimum(size, extent), size)
    return float(out[0]), float(out[1])


def travels_along_axes(boxes: np.ndarray, cfg: RefinementConfig) -> bool:
    """Whether the travel from the first to the last of ``boxes`` (n, 7) runs within
    ``axis_tolerance`` of the axis (modulo pi) of every box with ``l >= elongated * w``."""
    d = boxes[-1, :2] - boxes[0, :2]
    travel = np.arctan2(d[1], d[0])
    axis = boxes[boxes[:, 3] >= cfg.elongated * boxes[:, 4], 6]
    off = np.abs(normalize_yaw(2.0 * (travel - axis))) / 2.0  # angle to the axis, in [0, pi/2]
    return bool(np.all(off <= cfg.axis_tolerance))


def fit_track(times: np.ndarray, frames: np.ndarray, boxes: np.ndarray, weights: np.ndarray, model: MotionModel,
              cfg: RefinementConfig, scores: np.ndarray | None = None) -> TrackFit | None:
    """Refine one track observed at ``frames`` (n,) increasing frame indices into ``times`` (F,) s,
    with global ``boxes`` (n, 7), ``weights`` (n,) > 0 and detector ``scores`` (n,) (see the module
    doc; without scores every centre has the same noise). None: a two-box track whose motion is
    undetermined (its travel crosses its boxes' axes)."""
    span = np.arange(frames[0], frames[-1] + 1)
    slot = {int(k): i for i, k in enumerate(frames)}
    centres = [boxes[slot[int(k)], :2] if int(k) in slot else None for k in span]
    per_box = centre_noise(scores) if cfg.score_noise and scores is not None else np.ones(len(frames))
    noise = np.array([per_box[slot[int(k)]] if int(k) in slot else 1.0 for k in span])
    states, _ = smooth(model, times[span], centres, noise)
    size = np.array([weighted_median(boxes[:, c], weights) for c in (3, 4, 5)])
    bottoms = boxes[:, 2] - boxes[:, 5] / 2.0
    duration = float(times[span[-1]] - times[span[0]])
    travel = float(np.hypot(*(states[-1, :2] - states[0, :2])))
    heading = motion_heading(states[:, 2:], cfg.speed_threshold)
    moving = (duration > 0 and travel / duration > cfg.speed_threshold and travel > cfg.static_drift * size[0]
              and heading is not None)
    if moving and len(frames) == 2 and not travels_along_axes(boxes, cfg):
        return None
    if moving:  # the trajectory and velocity without the boxes off its line
        states = robust_smooth(model, times[span], centres, noise, cfg)
        heading = motion_heading(states[:, 2:], cfg.speed_threshold)
        moving = heading is not None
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
