"""One scene's pseudo labels refined over time: association, per-track refinement, recall.

:func:`track_scene` takes the pseudo labels of all frames of a scene (a :class:`Boxes` of the
``labels`` fields, LiDAR frame of each row's frame) and the scene's frames (times, poses, points)
and returns the refined rows plus the boxes the tracks add, each with ``track_ids`` and
``changed`` (the fields the track changed: ``size``, ``yaw``, ``center``, ``velocity``,
``score``, ``class``, or ``added`` for a new box). Boxes are associated and refined in the global
frame (:mod:`labelfactory.tracking.world`) and written back in the LiDAR frame of their frame.
A track too short to fit, or of two boxes whose motion is undetermined
(:func:`~labelfactory.tracking.refinement.fit_track`), keeps its boxes but takes the size their
returns show (one size per rigid object, of one observation).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from labelfactory.boxes import Boxes, object_array
from labelfactory.geometry.iou import bev_iou
from labelfactory.geometry.boxes import normalize_yaw, points_to_box_local
from labelfactory.tracking.association import AssociationConfig, associate
from labelfactory.tracking.recall import RecallConfig, is_flicker, lidar_support, track_score
from labelfactory.tracking.refinement import (RefinementConfig, TrackFit, fit_track, footprint_from_returns,
                                                height_from_returns)
from labelfactory.tracking.world import to_global, to_lidar, velocity_to_lidar

#: Tolerances below which a refined field counts as unchanged (centre and size m, yaw rad, score).
_EPS = {"center": 1e-3, "size": 1e-3, "yaw": 1e-3, "score": 1e-6}


@dataclass(frozen=True)
class SceneFrames:
    """The frames of a scene in time order: ``frame_ids`` (F,), ``times`` (F,) seconds, ``poses``
    (F, 4, 4) lidar -> global, ``points(k)`` the LiDAR points (P, >=3) of frame k."""

    frame_ids: list[str]
    times: np.ndarray
    poses: np.ndarray
    points: Callable[[int], np.ndarray]


@dataclass
class SceneStats:
    tracks: int = 0
    moving: int = 0
    flicker_dropped: int = 0
    added: int = 0
    dropped_ids: list[str] = field(default_factory=list)


def track_scene(frames: SceneFrames, pseudo: Boxes, others: Boxes, scene_id: str, assoc: AssociationConfig,
                refine: RefinementConfig, recall: RecallConfig) -> tuple[Boxes, SceneStats]:
    """Refined ``pseudo`` rows (fields ``ids, frame_ids, classes, scores, sources, parents,
    velocity``) and added rows, in frame order, each with ``track_ids`` and ``changed``.
    ``others``: the scene's other rows (seen GT), which added boxes must not overlap."""
    stats = SceneStats()
    if not len(pseudo):
        return _with_track_fields(pseudo, [""] * 0, []), stats
    index = {f: k for k, f in enumerate(frames.frame_ids)}
    frame_of = np.array([index[f] for f in pseudo.frame_ids], dtype=np.int64)
    boxes_g = np.zeros_like(pseudo.boxes)
    for k in np.unique(frame_of):
        boxes_g[frame_of == k] = to_global(pseudo.boxes[frame_of == k], frames.poses[k])
    cache: dict[int, np.ndarray] = {}

    def points(k: int) -> np.ndarray:
        if k not in cache:
            cache[k] = frames.points(k)
        return cache[k]

    support = np.zeros(len(pseudo))
    for k in np.unique(frame_of):
        support[frame_of == k] = lidar_support(points(int(k)), pseudo.boxes[frame_of == k], recall.ground_clearance)
    weights = np.maximum(pseudo.scores, 1e-3) * (1.0 + support)
    track_of = associate(frames.times, frame_of, boxes_g[:, :2], boxes_g[:, 3] * boxes_g[:, 4], pseudo.classes, assoc)

    boxes = pseudo.boxes.copy()
    velocity = pseudo.velocity.copy()
    scores = pseudo.scores.copy()
    classes = pseudo.classes.copy()
    changed = [[] for _ in range(len(pseudo))]
    keep = np.ones(len(pseudo), dtype=bool)
    track_ids = [""] * len(pseudo)
    added: list[dict] = []
    model = assoc.motion()
    for t in np.unique(track_of):
        rows = np.flatnonzero(track_of == t)
        rows = rows[np.argsort(frame_of[rows], kind="stable")]
        tid = f"{scene_id}:{int(t)}"
        stats.tracks += 1
        if is_flicker(pseudo.scores[rows], recall):
            keep[rows] = False
            stats.flicker_dropped += 1
            stats.dropped_ids.extend(str(i) for i in pseudo.ids[rows])
            continue
        for r in rows:
            track_ids[r] = tid
        cls = _track_class(classes[rows], weights[rows])
        for r in rows:
            if classes[r] != cls:
                classes[r] = cls
                changed[r].append("class")
        score = track_score(pseudo.scores[rows], recall) if recall.rescore else None
        if score is not None:
            for r in rows:
                if abs(scores[r] - score) > _EPS["score"]:
                    scores[r] = score
                    changed[r].append("score")
        fit = (fit_track(frames.times, frame_of[rows], boxes_g[rows], weights[rows], model, refine, pseudo.scores[rows])
               if len(rows) >= max(assoc.confirm_hits, 2) else None)
        if fit is None:  # too short to fit, or two boxes of undetermined motion: kept as observed
            _refit_single_size(rows, frame_of, frames, boxes_g, boxes, points, recall.ground_clearance, refine,
                               changed)
            continue
        stats.moving += int(fit.moving)
        _refit_size(fit, rows, frame_of, frames, points, recall.ground_clearance, refine)
        _apply(fit, rows, frame_of, frames, boxes, velocity, changed)
        if recall.fill_gaps:
            added += _gap_boxes(fit, rows, frame_of, frames, pseudo, others, points, tid, cls,
                                (score if score is not None else float(np.mean(pseudo.scores[rows]))) * recall.added_factor,
                                recall, added)
    stats.added = len(added)
    out = Boxes(boxes, ids=pseudo.ids, frame_ids=pseudo.frame_ids, classes=classes, scores=scores,
                sources=pseudo.sources, parents=pseudo.parents, velocity=velocity)
    out = _with_track_fields(out, track_ids, changed)[keep]
    order_keys = [frame_of[keep]]
    if added:
        extra = Boxes(np.array([a["box"] for a in added]), ids=object_array([a["id"] for a in added]),
                      frame_ids=object_array([frames.frame_ids[a["frame"]] for a in added]),
                      classes=object_array([a["class"] for a in added]), scores=np.array([a["score"] for a in added]),
                      sources=object_array(["track"] * len(added)), parents=object_array([a["parents"] for a in added]),
                      velocity=np.array([a["velocity"] for a in added]).reshape(-1, 2))
        out = Boxes.cat([out, _with_track_fields(extra, [a["track"] for a in added], [["added"] for _ in added])])
        order_keys.append(np.array([a["frame"] for a in added], dtype=np.int64))
    order = np.argsort(np.concatenate(order_keys), kind="stable")
    return out[order], stats


def _with_track_fields(b: Boxes, track_ids: list[str], changed: list[list[str]]) -> Boxes:
    return b.with_fields(track_ids=object_array(list(track_ids)), changed=object_array([list(c) for c in changed]))


def _track_class(classes: np.ndarray, weights: np.ndarray) -> str:
    """The class with the largest summed weight (ties: the first seen)."""
    totals: dict[str, float] = {}
    for c, w in zip(classes, weights):
        totals[str(c)] = totals.get(str(c), 0.0) + float(w)
    return max(totals, key=lambda c: totals[c])


def _refit_size(fit: TrackFit, rows: np.ndarray, frame_of: np.ndarray, frames: SceneFrames, points,
                clearance: float, cfg: RefinementConfig) -> None:
    """Refit the fit's height (raised to the returns over its footprint, bottom kept) and footprint
    (shrunk to the returns in and around it, centre kept) from the returns of its observed frames
    (in place)."""
    if not (cfg.refit_height or cfg.refit_footprint):
        return
    h = float(fit.boxes[0, 5])
    heights, local_xy = [], []
    for r in rows:
        k = int(frame_of[r])
        box = to_lidar(fit.boxes[k - int(fit.frames[0]) : k - int(fit.frames[0]) + 1], frames.poses[k])[0]
        pts = points(k)
        ml, mw = cfg.footprint_margin * box[3], cfg.footprint_margin * box[4]
        near = np.hypot(pts[:, 0] - box[0], pts[:, 1] - box[1]) <= np.hypot(box[3] + 2 * ml, box[4] + 2 * mw) / 2.0
        local = points_to_box_local(pts[near], box[None])[0]
        up = local[:, 2] + h / 2.0  # height above the bottom
        body = (up >= clearance) & (up <= h + cfg.headroom)
        inside = (np.abs(local[:, 0]) <= box[3] / 2) & (np.abs(local[:, 1]) <= box[4] / 2) & body
        grown = (np.abs(local[:, 0]) <= box[3] / 2 + ml) & (np.abs(local[:, 1]) <= box[4] / 2 + mw) & body & (up <= h)
        heights.append(up[inside])
        local_xy.append(local[grown, :2])
    new = height_from_returns(np.concatenate(heights) if heights else np.zeros(0), h, cfg)
    if new > h:
        fit.boxes[:, 2] += (new - h) / 2.0
        fit.boxes[:, 5] = new
    l, w = float(fit.boxes[0, 3]), float(fit.boxes[0, 4])
    fit.boxes[:, 3], fit.boxes[:, 4] = footprint_from_returns(local_xy, l, w, cfg)


def _refit_single_size(rows: np.ndarray, frame_of: np.ndarray, frames: SceneFrames, boxes_g: np.ndarray,
                       boxes: np.ndarray, points, clearance: float, cfg: RefinementConfig,
                       changed: list[list[str]]) -> None:
    """A track too short to fit keeps its boxes but takes the size its own returns show
    (:func:`_refit_size` over a track of that box alone; centre x, y and yaw kept, in place)."""
    for r in rows:
        k = int(frame_of[r])
        fit = TrackFit(frames=np.array([k]), boxes=boxes_g[r : r + 1].copy(), velocity=np.zeros((1, 2)), moving=False)
        _refit_size(fit, np.array([r]), frame_of, frames, points, clearance, cfg)
        new = to_lidar(fit.boxes, frames.poses[k])[0]
        if abs(new[2] - boxes[r, 2]) > _EPS["center"]:
            changed[r].append("center")  # a raised height keeps the bottom
        if np.abs(new[3:6] - boxes[r, 3:6]).max() > _EPS["size"]:
            changed[r].append("size")
        boxes[r, 2:6] = new[2:6]


def _apply(fit: TrackFit, rows: np.ndarray, frame_of: np.ndarray, frames: SceneFrames, boxes: np.ndarray,
           velocity: np.ndarray, changed: list[list[str]]) -> None:
    """Write the fit's boxes and velocities of the observed frames back, in each LiDAR frame."""
    for r in rows:
        k = int(frame_of[r])
        i = k - int(fit.frames[0])
        new = to_lidar(fit.boxes[i : i + 1], frames.poses[k])[0]
        old = boxes[r]
        if np.hypot(*(new[:3] - old[:3])[:2]) > _EPS["center"] or abs(new[2] - old[2]) > _EPS["center"]:
            changed[r].append("center")
        if np.abs(new[3:6] - old[3:6]).max() > _EPS["size"]:
            changed[r].append("size")
        if abs(float(normalize_yaw(new[6] - old[6]))) > _EPS["yaw"]:
            changed[r].append("yaw")
        boxes[r] = new
        velocity[r] = velocity_to_lidar(fit.velocity[i : i + 1], frames.poses[k])[0]
        changed[r].append("velocity")


def _gap_boxes(fit: TrackFit, rows, frame_of, frames: SceneFrames, pseudo: Boxes, others: Boxes, points, tid: str,
               cls: str, score: float, recall: RecallConfig, added: list[dict]) -> list[dict]:
    """Interpolated boxes of the frames of ``fit`` without an observation (see recall's doc)."""
    seen = {int(frame_of[r]): r for r in rows}
    out = []
    for i, k in enumerate(int(k) for k in fit.frames):
        if k in seen:
            continue
        box = to_lidar(fit.boxes[i : i + 1], frames.poses[k])
        if lidar_support(points(k), box, recall.ground_clearance)[0] < recall.min_points:
            continue
        fid = frames.frame_ids[k]
        near = [pseudo.boxes[pseudo.frame_ids == fid], others.boxes[others.frame_ids == fid],
                np.array([a["box"] for a in added + out if a["frame"] == k]).reshape(-1, 7)]
        near = np.concatenate(near)
        if len(near) and bev_iou(box, near).max() > recall.max_overlap:
            continue
        before = max(f for f in seen if f < k)
        after = min(f for f in seen if f > k)
        out.append({"box": box[0], "frame": k, "id": f"track:{tid}:{fid}", "class": cls, "score": score,
                    "parents": [str(pseudo.ids[seen[before]]), str(pseudo.ids[seen[after]])], "track": tid,
                    "velocity": velocity_to_lidar(fit.velocity[i : i + 1], frames.poses[k])[0]})
    return out
