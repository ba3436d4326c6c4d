"""Exports for external evaluators: the nuScenes submission JSON (and KITTI labels, re-exported
from :mod:`labelfactory.eval.kitti_labels`), each with its importer.

nuScenes submission (what ``nuscenes-devkit``'s ``DetectionEval`` reads)::

    {"meta": {"use_camera": false, "use_lidar": true, ...},
     "results": {sample_token: [{"sample_token", "translation": [x, y, z],   # global, box centre
                                 "size": [w, l, h], "rotation": [w, x, y, z], # global quaternion
                                 "velocity": [vx, vy],                       # global, m/s; NaN: unknown
                                 "detection_name", "detection_score", "attribute_name"}, ...]}}

Boxes go lidar -> ego -> global exactly as OpenPCDet's exporter (``Box.rotate`` then
``translate`` with ``calibrated_sensor`` and ``ego_pose``; velocities are rotated too). Every
evaluated sample must appear (possibly with an empty list), at most 500 boxes each.

Unknown velocity is written as ``[NaN, NaN]``, never ``[0, 0]`` (which the devkit scores as
"standing still"); the devkit reads NaN and leaves it out of the AVE, as ``labelfactory eval`` does.
Why NaN is the least wrong value: :mod:`labelfactory.export.nuscenes_submission`.

Attributes (:func:`default_attributes`): from the global speed as CenterPoint's and OpenPCDet's
nuScenes exports do without an attribute head; a box of unknown speed gets its class's most
frequent attribute (:data:`FALLBACK_ATTRIBUTE`), not the stationary branch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from labelfactory.classes import CLASSES
from labelfactory.errors import DataError
from labelfactory.eval.boxes import EvalBoxes
from labelfactory.eval.kitti_labels import (  # noqa: F401  (re-exported)
    KittiLabels,
    boxes_to_kitti,
    kitti_label_lines,
    kitti_to_boxes,
    parse_kitti_labels,
    read_kitti_labels,
    write_kitti_labels,
)
from labelfactory.geometry.boxes import as_boxes, normalize_yaw, rotation_z
from labelfactory.geometry.rotations import matrix_to_quaternion, quaternion_to_matrix

#: ``meta`` block of a LiDAR-only submission.
LIDAR_ONLY_META: Mapping[str, bool] = {
    "use_camera": False,
    "use_lidar": True,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}

#: Speed (m/s, global xy) above which OpenPCDet's exporter calls an object moving.
MOVING_SPEED = 0.2

#: OpenPCDet's fallback attribute: the most frequent one of each class in nuScenes train
#: (``argmax`` of ``cls_attr_dist``; all-zero histograms of barrier/cone give the first key,
#: 'cycle.with_rider', which is harmless since their attribute error is excluded).
FALLBACK_ATTRIBUTE: Mapping[str, str] = {
    "car": "vehicle.parked",
    "truck": "vehicle.parked",
    "bus": "vehicle.moving",
    "trailer": "vehicle.parked",
    "construction_vehicle": "vehicle.parked",
    "pedestrian": "pedestrian.moving",
    "motorcycle": "cycle.without_rider",
    "bicycle": "cycle.without_rider",
    "traffic_cone": "cycle.with_rider",
    "barrier": "cycle.with_rider",
}
_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")
_CYCLES = ("bicycle", "motorcycle")


@dataclass(frozen=True)
class FrameDetections:
    """Detections of one frame in its LiDAR frame, with the frame's poses.

    ``boxes`` (N, 7) labelfactory convention ``(x, y, z, l, w, h, yaw)``; ``names`` (N,)
    detection classes; ``scores`` (N,); ``lidar2ego`` / ``ego2global`` (4, 4) rigid transforms;
    ``velocity`` (N, 2) m/s in the LiDAR frame, a row of NaN (or None: every row) where unknown
    (exported as NaN, see the module docstring); ``attributes`` (N,) or None (from the speed,
    :func:`default_attributes`).
    """

    sample_token: str
    boxes: np.ndarray
    names: Sequence[str] | np.ndarray
    scores: np.ndarray
    lidar2ego: np.ndarray
    ego2global: np.ndarray
    velocity: np.ndarray | None = None
    attributes: Sequence[str] | np.ndarray | None = None

    def __post_init__(self) -> None:
        where = f"detections of sample {self.sample_token!r}"
        boxes = as_boxes(np.asarray(self.boxes, dtype=np.float64).reshape(-1, 7), "boxes")
        n = boxes.shape[0]
        names = np.asarray(self.names, dtype=str).reshape(-1)
        scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        vel = np.full((n, 2), np.nan) if self.velocity is None else np.asarray(self.velocity, np.float64).reshape(-1, 2)
        if names.shape[0] != n or scores.shape[0] != n or vel.shape[0] != n:
            raise DataError(f"{n} boxes but {names.shape[0]} names, {scores.shape[0]} scores, {vel.shape[0]} velocities",
                            where=where, fix="give one name, score and velocity per box")
        for what, arr in (("boxes", boxes), ("scores", scores)):
            if not np.all(np.isfinite(arr)):
                raise DataError(f"{what} must be finite (the devkit refuses NaN there)", where=where,
                                fix="drop or repair the boxes")
        unknown = np.isnan(vel).all(axis=1)
        if not np.all(np.isfinite(vel[~unknown])):
            raise DataError("a velocity must be finite, or NaN in both components for unknown", where=where,
                            fix="repair the velocities, or set both components to NaN where the velocity is unknown")
        unknown = sorted(set(names.tolist()) - set(CLASSES))
        if unknown:
            raise DataError(f"unknown detection classes {unknown}", where=where, fix=f"use one of {', '.join(CLASSES)}")
        for name in ("lidar2ego", "ego2global"):
            object.__setattr__(self, name, _rigid(getattr(self, name), f"{where}: {name}"))
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "velocity", vel)
        if self.attributes is not None:
            object.__setattr__(self, "attributes", np.asarray(self.attributes, dtype=str).reshape(n))


def _rigid(matrix: np.ndarray, where: str) -> np.ndarray:
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise DataError(f"expected a finite 4x4 matrix, got shape {m.shape}", where=where, fix="check the poses")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0 or not np.allclose(m[3], [0, 0, 0, 1]):
        raise DataError("not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)", where=where,
                        fix="pass the calibrated_sensor / ego_pose transforms as 4x4 homogeneous matrices")
    return m


def lidar_to_global(
    boxes: np.ndarray, velocity: np.ndarray | None, lidar2ego: np.ndarray, ego2global: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """LiDAR boxes ``(N, 7)`` -> global ``translation (N, 3)``, ``size (N, 3)`` as (w, l, h),
    ``rotation (N, 4)`` quaternions (w, x, y, z) and ``velocity (N, 2)`` (None or NaN rows: NaN, unknown)."""
    b = as_boxes(boxes)
    t = np.asarray(ego2global, dtype=np.float64) @ np.asarray(lidar2ego, dtype=np.float64)
    rot = t[:3, :3]
    translation = b[:, :3] @ rot.T + t[:3, 3]
    rotation = matrix_to_quaternion(rot[None] @ rotation_z(b[:, 6]))
    vel = np.full((b.shape[0], 2), np.nan) if velocity is None else np.asarray(velocity, dtype=np.float64).reshape(-1, 2)
    vel_global = (np.concatenate([vel, np.zeros((vel.shape[0], 1))], axis=1) @ rot.T)[:, :2]
    return translation, b[:, [4, 3, 5]], rotation, vel_global


def global_to_lidar(
    translation: np.ndarray,
    size_wlh: np.ndarray,
    rotation: np.ndarray,
    velocity: np.ndarray,
    lidar2ego: np.ndarray,
    ego2global: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`lidar_to_global`: ``boxes (N, 7)`` and LiDAR ``velocity (N, 2)``.

    The yaw is the heading of the box x axis in the LiDAR frame; the velocity is the LiDAR-plane
    velocity whose global xy part is ``velocity`` (exact inverse, also for tilted poses).
    """
    t = np.asarray(ego2global, dtype=np.float64) @ np.asarray(lidar2ego, dtype=np.float64)
    rot = t[:3, :3]
    translation = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    n = translation.shape[0]
    centre = (translation - t[:3, 3]) @ rot
    local = rot.T[None] @ quaternion_to_matrix(np.asarray(rotation, dtype=np.float64).reshape(n, 4))
    yaw = normalize_yaw(np.arctan2(local[:, 1, 0], local[:, 0, 0]))
    wlh = np.asarray(size_wlh, dtype=np.float64).reshape(n, 3)
    boxes = np.concatenate([centre, wlh[:, [1, 0, 2]], yaw[:, None]], axis=1)
    vel = np.linalg.solve(rot[:2, :2], np.asarray(velocity, dtype=np.float64).reshape(n, 2).T).T if n else np.zeros((0, 2))
    return boxes, vel


def default_attributes(names: Sequence[str] | np.ndarray, velocity_global: np.ndarray) -> np.ndarray:
    """Attributes from the global speed (CenterPoint's / OpenPCDet's nuScenes export; affects only
    mAAE), ``(N,) str``; ``velocity_global`` (N, 2) m/s, NaN rows unknown.

    Faster than :data:`MOVING_SPEED`: vehicles 'vehicle.moving', cycles 'cycle.with_rider'; not
    faster: pedestrians 'pedestrian.standing', buses 'vehicle.stopped'; everything else, and every
    box of unknown speed, the class's :data:`FALLBACK_ATTRIBUTE`.
    """
    names = np.asarray(names, dtype=str).reshape(-1)
    v = np.asarray(velocity_global, dtype=np.float64).reshape(-1, 2)
    speed = np.sqrt(v[:, 0] ** 2 + v[:, 1] ** 2)
    moving, still = speed > MOVING_SPEED, speed <= MOVING_SPEED  # both False when the speed is unknown (NaN)
    out = np.array([FALLBACK_ATTRIBUTE[n] for n in names.tolist()], dtype="<U32")
    out[moving & np.isin(names, _VEHICLES)] = "vehicle.moving"
    out[moving & np.isin(names, _CYCLES)] = "cycle.with_rider"
    out[still & (names == "pedestrian")] = "pedestrian.standing"
    out[still & (names == "bus")] = "vehicle.stopped"
    return out


def nuscenes_submission(
    frames: Iterable[FrameDetections],
    meta: Mapping[str, bool] | None = None,
    max_boxes_per_sample: int = 500,
    keep_top: bool = False,
) -> dict:
    """The submission dict of ``frames`` (one per sample, in order; empty frames included).

    More than ``max_boxes_per_sample`` boxes in a frame raise :class:`DataError` unless
    ``keep_top``, which keeps the highest-scoring ones (the devkit refuses larger samples).
    """
    results: dict[str, list[dict]] = {}
    for f in frames:
        if f.sample_token in results:
            raise DataError(f"sample {f.sample_token!r} given twice", where="nuscenes submission",
                            fix="merge the detections of a sample into one FrameDetections")
        keep = np.arange(len(f.scores))
        if keep.size > max_boxes_per_sample:
            if not keep_top:
                raise DataError(f"{keep.size} boxes, the devkit allows at most {max_boxes_per_sample} per sample",
                                where=f"sample {f.sample_token!r}",
                                fix="pass keep_top=True to keep the highest-scoring boxes, or filter by score first")
            keep = np.sort(np.argsort(-f.scores, kind="stable")[:max_boxes_per_sample])
        translation, size, rotation, vel = lidar_to_global(f.boxes[keep], f.velocity[keep], f.lidar2ego, f.ego2global)
        names = f.names[keep]
        attrs = default_attributes(names, vel) if f.attributes is None else f.attributes[keep]
        results[f.sample_token] = [
            {
                "sample_token": f.sample_token,
                "translation": translation[i].tolist(),
                "size": size[i].tolist(),
                "rotation": rotation[i].tolist(),
                "velocity": vel[i].tolist(),
                "detection_name": str(names[i]),
                "detection_score": float(f.scores[keep[i]]),
                "attribute_name": str(attrs[i]),
            }
            for i in range(keep.size)
        ]
    return {"meta": dict(meta or LIDAR_ONLY_META), "results": results}


def write_nuscenes_submission(path: str | Path, frames: Iterable[FrameDetections], **kwargs) -> Path:
    """Write :func:`nuscenes_submission` as JSON, unknown velocities as ``NaN`` (see the module
    docstring); returns the path."""
    path = Path(path)
    payload = nuscenes_submission(frames, **kwargs)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload))
    return path


def load_submission(path: str | Path) -> dict:
    """Read and check a submission file: ``{"meta": ..., "results": {token: [box, ...]}}``."""
    path = Path(path)
    try:
        payload = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError("submission file not found", where=path, fix="check the path") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"not valid JSON: {exc}", where=path, fix="re-export the submission") from None
    if not isinstance(payload, dict) or not isinstance(payload.get("results"), dict):
        raise DataError("no 'results' mapping (sample token -> list of boxes)", where=path,
                        fix="write the nuScenes submission format (see labelfactory.eval.export)")
    for token, boxes in payload["results"].items():
        if not isinstance(boxes, list) or any(not isinstance(b, dict) or b.get("sample_token") != token for b in boxes):
            raise DataError(f"results[{token!r}] must be a list of boxes whose sample_token is {token!r}", where=path,
                            fix="re-export the submission")
    return payload


def read_nuscenes_submission(path: str | Path) -> EvalBoxes:
    """A submission file as global-frame :class:`EvalBoxes`, rows in results order (devkit order)."""
    payload = load_submission(path)
    return EvalBoxes.from_records((b for boxes in payload["results"].values() for b in boxes), source=str(path))


def submission_to_frame(
    results: Sequence[Mapping], sample_token: str, lidar2ego: np.ndarray, ego2global: np.ndarray
) -> FrameDetections:
    """The boxes of one sample of a submission back in the LiDAR frame (inverse of the export)."""
    where = f"submission sample {sample_token!r}"
    try:
        translation = np.array([b["translation"] for b in results], dtype=np.float64).reshape(-1, 3)
        size = np.array([b["size"] for b in results], dtype=np.float64).reshape(-1, 3)
        rotation = np.array([b["rotation"] for b in results], dtype=np.float64).reshape(-1, 4)
        velocity = np.array([b["velocity"] for b in results], dtype=np.float64).reshape(-1, 2)
        names = [b["detection_name"] for b in results]
        scores = np.array([b["detection_score"] for b in results], dtype=np.float64)
        attributes = [b.get("attribute_name", "") for b in results]
    except (KeyError, ValueError, TypeError) as exc:
        raise DataError(f"malformed box: {exc}", where=where, fix="re-export the submission") from None
    l2e, e2g = _rigid(lidar2ego, f"{where}: lidar2ego"), _rigid(ego2global, f"{where}: ego2global")
    boxes, vel = global_to_lidar(translation, size, rotation, velocity, l2e, e2g)
    return FrameDetections(sample_token, boxes, names, scores, l2e, e2g, vel, attributes)
