"""A run's boxes in the GLOBAL frame, as the devkit scores them.

* :func:`prediction_boxes`: rows of a ``labels`` / ``proposals`` stage, LiDAR -> ego -> global
  with each frame's stored ``lidar2ego`` and ``ego2global`` by
  :func:`~labelfactory.eval.export.lidar_to_global` (the nuScenes-submission exporter's transform:
  centre and box rotation through the full rotation, velocity ``(vx, vy, 0)`` rotated, NaN kept),
  yaw = ``quaternion_yaw`` of the box quaternion, attribute by
  :func:`~labelfactory.eval.export.default_attributes` from the global speed (unknown speed: the
  class's most frequent attribute), ``ego_translation`` = centre minus the ego position. These are
  the numbers the devkit reads from ``labelfactory export --format nuscenes-submission``.
* :func:`ingest_gt_boxes`: the ingest frames' GT taken back to the global frame (the exact
  inverse of the adapters' conversion: centre through the pose, the heading of a level box,
  velocity whose LiDAR-plane part is the stored one, the stored attribute), for datasets without
  nuScenes tables; their float32 storage bounds the agreement with a devkit run to about 1e-6 m.
  :mod:`labelfactory.eval.nuscenes_gt` reads GT from the tables themselves.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from labelfactory.eval.boxes import EvalBoxes
from labelfactory.eval.export import default_attributes, lidar_to_global
from labelfactory.geometry.rotations import quaternion_yaw
from labelfactory.schemas.codecs import box_array


def frame_poses(frames_tbl: pa.Table) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """frame id -> ``(lidar2ego, ego2global)``, (4, 4) each, of the ingest frames."""
    cols = (frames_tbl.column(c).to_pylist() for c in ("frame_id", "lidar2ego", "ego2global"))
    return {f: (np.asarray(l, dtype=np.float64).reshape(4, 4), np.asarray(e, dtype=np.float64).reshape(4, 4))
            for f, l, e in zip(*cols)}


def _velocity(tbl: pa.Table) -> np.ndarray:
    if "vx" not in tbl.column_names:
        return np.full((tbl.num_rows, 2), np.nan)
    return np.stack([tbl.column(c).to_numpy(zero_copy_only=False).astype(np.float64) for c in ("vx", "vy")], axis=1)


def _by_frame(tbl: pa.Table) -> dict[str, np.ndarray]:
    fids = np.asarray(tbl.column("frame_id").to_pylist(), dtype=object)
    uniq, first = np.unique(fids.astype(str), return_index=True)
    return {str(u): np.flatnonzero(fids == u) for u in uniq[np.argsort(first)]}


def prediction_boxes(frames_tbl: pa.Table, pred: pa.Table, source: str = "predictions") -> EvalBoxes:
    """Global-frame :class:`EvalBoxes` of the rows of ``pred`` (see the module docstring)."""
    if pred.num_rows == 0:
        return EvalBoxes.empty(source)
    poses = frame_poses(frames_tbl)
    boxes, vel = box_array(pred), _velocity(pred)
    names = np.asarray(pred.column("class_name").to_pylist(), dtype=str)
    n = pred.num_rows
    translation, size, yaw, vel_g, ego_t = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n), np.zeros((n, 2)), np.zeros((n, 3))
    for fid, rows in _by_frame(pred).items():
        lidar2ego, ego2global = poses[fid]
        t, s, q, v = lidar_to_global(boxes[rows], vel[rows], lidar2ego, ego2global)
        translation[rows], size[rows], yaw[rows], vel_g[rows] = t, s, quaternion_yaw(q), v
        ego_t[rows] = t - ego2global[:3, 3]
    score = pred.column("score").to_numpy(zero_copy_only=False).astype(np.float64)
    return EvalBoxes(sample=pred.column("frame_id").to_pylist(), name=names, translation=translation, size=size, yaw=yaw,
                     velocity=vel_g, attribute=default_attributes(names, vel_g), score=score,
                     ego_translation=ego_t, source=source)


def ingest_gt_boxes(frames_tbl: pa.Table, gt: pa.Table, source: str = "GT") -> EvalBoxes:
    """Global-frame :class:`EvalBoxes` of the flattened ingest GT ``gt`` (``rows.gt_table``)."""
    if gt.num_rows == 0:
        return EvalBoxes.empty(source)
    poses = frame_poses(frames_tbl)
    boxes, vel = box_array(gt), _velocity(gt)
    n = gt.num_rows
    translation, yaw, vel_g, ego_t = np.zeros((n, 3)), np.zeros(n), np.zeros((n, 2)), np.zeros((n, 3))
    for fid, rows in _by_frame(gt).items():
        lidar2ego, ego2global = poses[fid]
        lidar2global = ego2global @ lidar2ego
        rot, shift = lidar2global[:3, :3], lidar2global[:3, 3]
        translation[rows] = boxes[rows, :3] @ rot.T + shift
        c, s = np.cos(boxes[rows, 6]), np.sin(boxes[rows, 6])
        level = -(rot[2, 0] * c + rot[2, 1] * s) / rot[2, 2]  # LiDAR z of a heading that is level in global
        heading = np.stack([c, s, level], axis=1) @ rot.T
        yaw[rows] = np.arctan2(heading[:, 1], heading[:, 0])
        vel_g[rows] = np.linalg.solve(rot[:2, :2].T, vel[rows].T).T
        ego_t[rows] = translation[rows] - ego2global[:3, 3]
    attribute = gt.column("attribute").to_pylist() if "attribute" in gt.column_names else None
    return EvalBoxes(sample=gt.column("frame_id").to_pylist(), name=gt.column("class_name").to_pylist(),
                     translation=translation, size=boxes[:, [4, 3, 5]], yaw=yaw, velocity=vel_g, attribute=attribute,
                     num_pts=gt.column("num_points").to_numpy(), ego_translation=ego_t, source=source)
