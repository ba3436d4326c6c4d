"""Frame-to-frame association of boxes into tracks, in the global frame.

Each frame, every live track is predicted to the frame's time with the constant-velocity filter
(:mod:`labelfactory.tracking.kalman`) and the frame's boxes are assigned to tracks by the Hungarian
method (``scipy.optimize.linear_sum_assignment``) on the BEV distance between predicted and
observed centres (m). A pair is allowed only when

* the box and the track are in the same class group (:meth:`AssociationConfig.group_of`: one group
  per class unless ``groups`` lists classes that may share a track),
* their BEV footprints (l * w) differ by at most a factor ``size_ratio``, and
* the distance is within the gate ``gate_m + 3 sigma`` (sigma: the predicted centre's standard
  deviation), capped at ``gate_m + max_speed * dt`` (no object moves faster than ``max_speed``).

Births and deaths have hysteresis: an unassigned box starts a *tentative* track, which becomes
*confirmed* after ``confirm_hits`` observations; a tentative track survives up to
``tentative_misses`` frames in a row without a box, a confirmed one up to ``max_gap_s`` seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import Field
from scipy.optimize import linear_sum_assignment

from labelfactory.config import Section
from labelfactory.tracking.kalman import MotionModel, innovation_cov, predict, update

_BLOCKED = 1e9


class AssociationConfig(Section):
    """Gates (m, m/s, s) and hysteresis of the association; see the module doc."""

    #: base association gate, metres (BEV distance of a box to a track's predicted centre; + 3 sigma).
    gate_m: float = Field(default=2.0, gt=0.0)
    #: the gate is capped at gate_m + max_speed x dt: no object moves faster, m/s.
    max_speed: float = Field(default=20.0, gt=0.0)
    #: a box joins a track only if their BEV footprints (l x w) differ by at most this factor.
    size_ratio: float = Field(default=2.5, ge=1.0)
    #: observations that turn a tentative track into a confirmed one.
    confirm_hits: int = Field(default=2, ge=1)
    #: frames in a row without a box a tentative track survives (2: a far object seen every third frame links up).
    tentative_misses: int = Field(default=2, ge=0)
    #: seconds without a box after which a confirmed track dies.
    max_gap_s: float = Field(default=2.0, ge=0.0)
    #: lists of classes that may share a track (e.g. [["car", "truck"]]); empty = one group per class.
    groups: list[list[str]] = []
    #: white-noise acceleration of the constant-velocity Kalman filter, m/s^2 per axis.
    accel_std: float = Field(default=2.0, gt=0.0)
    #: measurement noise of an observed BEV centre, metres per axis.
    meas_std: float = Field(default=0.5, gt=0.0)
    #: velocity uncertainty of a new track (it starts at zero velocity), m/s.
    init_speed_std: float = Field(default=10.0, gt=0.0)

    def group_of(self, class_name: str) -> str:
        for i, g in enumerate(self.groups):
            if class_name in g:
                return f"group{i}"
        return class_name

    def motion(self) -> MotionModel:
        return MotionModel(accel_std=self.accel_std, meas_std=self.meas_std, init_speed_std=self.init_speed_std)


@dataclass
class _Track:
    index: int
    group: str
    x: np.ndarray
    P: np.ndarray
    time: float
    footprint: float
    hits: int = 1
    misses: int = 0
    rows: list[int] = field(default_factory=list)


def associate(times: np.ndarray, frame_of: np.ndarray, centres: np.ndarray, footprints: np.ndarray,
              classes: np.ndarray, cfg: AssociationConfig) -> np.ndarray:
    """Track index of every box.

    ``times`` (F,) seconds of the frames, increasing; ``frame_of`` (N,) frame index of each box;
    ``centres`` (N, 2) global BEV centres (m); ``footprints`` (N,) l * w (m^2); ``classes`` (N,)
    class names. Returns (N,) int64 track indices, numbered in order of birth; boxes of one track
    lie in distinct frames.
    """
    model = cfg.motion()
    groups = np.array([cfg.group_of(str(c)) for c in classes], dtype=object)
    track_of = np.full(len(frame_of), -1, dtype=np.int64)
    live: list[_Track] = []
    born = 0
    for k, t in enumerate(np.asarray(times, dtype=np.float64)):
        rows = np.flatnonzero(frame_of == k)
        pairs = _assign(live, rows, t, centres, footprints, groups, model, cfg)
        matched_tracks, matched_rows = set(), set()
        for ti, r in pairs:
            tr = live[ti]
            x, P = predict(model, tr.x, tr.P, t - tr.time)
            tr.x, tr.P = update(model, x, P, centres[r])
            tr.time, tr.hits, tr.misses = t, tr.hits + 1, 0
            tr.footprint = float(footprints[r])
            tr.rows.append(int(r))
            track_of[r] = tr.index
            matched_tracks.add(ti)
            matched_rows.add(int(r))
        survivors = []
        for ti, tr in enumerate(live):
            if ti not in matched_tracks:
                tr.misses += 1
            if _alive(tr, t, cfg):
                survivors.append(tr)
        live = survivors
        for r in rows:
            if int(r) in matched_rows:
                continue
            x, P = model.initial(centres[r])
            live.append(_Track(born, groups[r], x, P, float(t), float(footprints[r]), rows=[int(r)]))
            track_of[r] = born
            born += 1
    return track_of


def _alive(tr: _Track, t: float, cfg: AssociationConfig) -> bool:
    if tr.hits < cfg.confirm_hits:
        return tr.misses <= cfg.tentative_misses
    return t - tr.time <= cfg.max_gap_s + 1e-9


def _assign(live: list[_Track], rows: np.ndarray, t: float, centres, footprints, groups, model: MotionModel,
            cfg: AssociationConfig) -> list[tuple[int, int]]:
    """(track position in ``live``, box row) pairs of the gated Hungarian assignment."""
    if not live or not len(rows):
        return []
    cost = np.full((len(live), len(rows)), _BLOCKED)
    for i, tr in enumerate(live):
        dt = t - tr.time
        x, P = predict(model, tr.x, tr.P, dt)
        sigma = float(np.sqrt(np.trace(innovation_cov(model, P)) / 2.0))
        gate = min(cfg.gate_m + 3.0 * sigma, cfg.gate_m + cfg.max_speed * dt)
        d = np.hypot(centres[rows, 0] - x[0], centres[rows, 1] - x[1])
        ratio = np.maximum(footprints[rows], tr.footprint) / np.maximum(np.minimum(footprints[rows], tr.footprint), 1e-6)
        ok = (groups[rows] == tr.group) & (ratio <= cfg.size_ratio) & (d <= gate)
        cost[i, ok] = d[ok]
    ti, ci = linear_sum_assignment(cost)
    return [(int(a), int(rows[b])) for a, b in zip(ti, ci) if cost[a, b] < _BLOCKED]
