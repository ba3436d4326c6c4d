"""``openpcdet``: the pool as the info list OpenPCDet's datasets read, ``labelfactory_infos_<stage>.pkl``.

A KITTI run (``dataset.kind = "kitti"``) gets the layout of ``KittiDataset`` (``kitti_infos_*.pkl``;
point ``DATA_PATH`` at the KITTI root, whose ``velodyne/`` and ``calib/`` it reads), every other
dataset the layout of ``NuScenesDataset`` (``nuscenes_infos_*.pkl``). OpenPCDet's box convention is
this package's (``x, y, z, dx, dy, dz, heading`` in the LiDAR frame, z at the centre).

nuScenes layout, one dict per frame with the keys of ``nuscenes_utils.fill_trainval_infos``:

* ``lidar_path`` (absolute: ``root_path / lidar_path`` is then that path), ``token`` (frame id),
  ``sweeps`` [] (single sweep), ``timestamp`` (s), ``ref_from_car`` = inv(lidar2ego),
  ``car_from_global`` = inv(ego2global) (4x4), ``cam_front_path`` / ``cam_intrinsic`` of the
  frame's first camera ("" / identity without one);
* ``gt_boxes`` (N, 9) float64: the box then ``vx, vy`` (NaN when unknown: set
  ``SET_NAN_VELOCITY_TO_ZEROS`` as for nuScenes' own infos); ``gt_boxes_velocity`` (N, 3)
  (``vx, vy, 0``); ``gt_names`` (N,) detection classes; ``gt_boxes_token`` (N,) row ids;
  ``num_lidar_pts`` (N,) points counted in the sweep (what ``FILTER_MIN_POINTS_IN_GT`` reads);
  ``num_radar_pts`` (N,) 0; ``gt_scores`` (N,) the pool's confidence (OpenPCDet ignores it).

KITTI layout, the keys of ``KittiDataset.get_infos``: ``point_cloud`` {``num_features``,
``lidar_idx``}, ``image`` {``image_idx``, ``image_shape`` (h, w)}, ``calib`` {``P2``, ``R0_rect``,
``Tr_velo_to_cam``} as 4x4 (``R0_rect`` folded into ``Tr_velo_to_cam``, ``R0_rect = I``: the same
LiDAR -> rect -> image maps), ``annos`` {``name`` (KITTI types), ``truncated``, ``occluded``,
``alpha``, ``bbox``, ``dimensions`` (l, h, w), ``location``, ``rotation_y``, ``score``,
``difficulty`` (OpenPCDet's ``get_kitti_obj_level``: 0 easy, 1 moderate, 2 hard, -1), ``index``,
``gt_boxes_lidar`` (N, 7), ``num_points_in_gt``}: the rows of :mod:`labelfactory.export.kitti`'s
label files (boxes outside the camera image are left out and counted in ``export.json``).

Plain dicts, lists, str, float and numpy arrays only. Pickle files run code when they are
loaded: load only infos you trust.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from labelfactory.boxes import Boxes
from labelfactory.data.frame import Frame
from labelfactory.data.lidar import lidar_format
from labelfactory.eval.kitti import DIFFICULTIES, MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT, kitti_files
from labelfactory.eval.kitti_labels import KittiLabels
from labelfactory.export import ExportFormat
from labelfactory.export.kitti import frame_labels
from labelfactory.export.pool import Pool, points_in


def _nuscenes_info(pool: Pool, frame: Frame, b: Boxes) -> dict:
    cam = frame.cameras[0] if frame.cameras else None
    vel = b.velocity
    return {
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
    }


def kitti_level(labels: KittiLabels) -> np.ndarray:
    """OpenPCDet's ``get_kitti_obj_level`` (2D height + 1 px, truncation, occlusion), (N,) int32."""
    height = labels.bbox[:, 3] - labels.bbox[:, 1] + 1
    level = np.full(len(labels), -1, dtype=np.int32)
    for k in reversed(range(len(DIFFICULTIES))):
        ok = (height >= MIN_HEIGHT[k]) & (labels.truncated <= MAX_TRUNCATION[k]) & (labels.occluded <= MAX_OCCLUSION[k])
        level[ok] = k
    return level


def _kitti_info(pool: Pool, frame: Frame, b: Boxes) -> dict | None:
    if not frame.cameras:
        pool.leave_out("frame has no camera", len(b))
        return None
    labels, visible, camera, lidar2rect = frame_labels(kitti_files(pool.config), frame, b)
    pool.leave_out("outside the camera image", int(np.sum(~visible)))
    labels, b = labels.select(visible), b[visible]
    p2 = np.eye(4)
    p2[:3] = camera.K @ (camera.lidar2cam @ np.linalg.inv(lidar2rect))[:3]
    n = len(b)
    return {
        "point_cloud": {"num_features": lidar_format(frame.lidar_format).dims, "lidar_idx": frame.frame_id},
        "image": {"image_idx": frame.frame_id, "image_shape": np.array([camera.height, camera.width], dtype=np.int32)},
        "calib": {"P2": p2, "R0_rect": np.eye(4), "Tr_velo_to_cam": np.asarray(lidar2rect, dtype=np.float64).copy()},
        "annos": {
            "name": labels.kitti_type.astype(str), "truncated": labels.truncated, "occluded": labels.occluded,
            "alpha": labels.alpha, "bbox": labels.bbox, "dimensions": labels.hwl[:, [2, 0, 1]],
            "location": labels.location, "rotation_y": labels.rotation_y, "score": labels.score,
            "difficulty": kitti_level(labels), "index": np.arange(n, dtype=np.int32), "gt_boxes_lidar": b.boxes,
            "num_points_in_gt": points_in(frame, b).astype(np.int32),
        },
    }


#: dataset kind -> info layout; every other kind gets the nuScenes layout.
_LAYOUTS = {"kitti": _kitti_info}


def write(pool: Pool, out_dir: Path) -> list[Path]:
    layout = _LAYOUTS.get(pool.config.dataset.kind, _nuscenes_info)
    infos = [info for frame, b in pool if (info := layout(pool, frame, b)) is not None]
    path = out_dir / f"labelfactory_infos_{pool.stage}.pkl"
    with open(path, "wb") as fh:
        pickle.dump(infos, fh, protocol=4)
    return [path]


FORMAT = ExportFormat("openpcdet", write, "OpenPCDet info .pkl (KITTI or nuScenes layout: gt_boxes, gt_names, num_lidar_pts)")
