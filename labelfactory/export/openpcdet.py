"""``openpcdet``: the pool as the info list OpenPCDet's ``NuScenesDataset`` reads.

Writes ``labelfactory_infos_<stage>.pkl``: a list with one dict per frame, the keys of
OpenPCDet's ``nuscenes_utils.fill_trainval_infos``:

* ``lidar_path`` (absolute: ``root_path / lidar_path`` is then that path), ``token`` (frame id),
  ``sweeps`` [] (single sweep), ``timestamp`` (s), ``ref_from_car`` = inv(lidar2ego),
  ``car_from_global`` = inv(ego2global) (4x4), ``cam_front_path`` / ``cam_intrinsic`` of the
  frame's first camera ("" / identity without one);
* ``gt_boxes`` (N, 9) float64: ``x, y, z, dx, dy, dz, heading`` in the LiDAR frame (OpenPCDet's
  box convention is this package's: z at the centre, heading about +z from +x) then ``vx, vy``
  (NaN when unknown: set ``SET_NAN_VELOCITY_TO_ZEROS`` as for nuScenes' own infos);
  ``gt_boxes_velocity`` (N, 3) (``vx, vy, 0``); ``gt_names`` (N,) detection classes;
  ``gt_boxes_token`` (N,) row ids; ``num_lidar_pts`` (N,) points counted in the sweep (what
  ``FILTER_MIN_POINTS_IN_GT`` reads); ``num_radar_pts`` (N,) 0; ``gt_scores`` (N,) the pool's
  confidence (OpenPCDet ignores it).

Plain dicts, lists, str, float and numpy arrays only. Pickle files run code when they are
loaded: load only infos you trust.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from labelfactory.export import ExportFormat
from labelfactory.export.pool import Pool, points_in


def write(pool: Pool, out_dir: Path) -> list[Path]:
    infos = []
    for frame, b in pool:
        cam = frame.cameras[0] if frame.cameras else None
        vel = b.velocity
        infos.append({
            "lidar_path": str(frame.lidar_path),
            "token": frame.frame_id,
            "sweeps": [],
            "timestamp": frame.timestamp / 1e6,
            "ref_from_car": np.linalg.inv(frame.lidar2ego),
            "car_from_global": np.linalg.inv(frame.ego2global),
            "cam_front_path": str(cam.image_path) if cam else "",
            "cam_intrinsic": cam.K.copy() if cam else np.eye(3),
            "gt_boxes": np.concatenate([b.boxes, vel], axis=1),
            "gt_boxes_velocity": np.concatenate([vel, np.zeros((len(b), 1))], axis=1),
            "gt_names": np.array([str(c) for c in b.classes], dtype=str).reshape(len(b)),
            "gt_boxes_token": np.array([str(i) for i in b.ids], dtype=str).reshape(len(b)),
            "num_lidar_pts": points_in(frame, b),
            "num_radar_pts": np.zeros(len(b), dtype=np.int64),
            "gt_scores": np.asarray(b.scores, dtype=np.float64),
        })
    path = out_dir / f"labelfactory_infos_{pool.stage}.pkl"
    with open(path, "wb") as fh:
        pickle.dump(infos, fh, protocol=4)
    return [path]


FORMAT = ExportFormat("openpcdet", write, "OpenPCDet nuScenes info .pkl (gt_boxes, gt_names, num_lidar_pts)")
