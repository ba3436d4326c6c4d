"""``mmdet3d``: an mmdetection3d v2 info file (``metainfo`` + ``data_list``) of the pool.

Writes ``labelfactory_infos_<stage>.pkl``, the layout of mmdetection3d's nuScenes infos (and
what :class:`labelfactory.data.nuscenes_info.NuScenesInfoAdapter` reads):

* ``metainfo``: ``categories`` {detection class: label} in the run's vocabulary
  order, ``dataset`` "labelfactory", ``info_version`` "1.1".
* one ``data_list`` entry per frame: ``token`` (frame id), ``sample_idx``, ``scene_token``,
  ``timestamp`` (s), ``ego2global`` (4x4), ``lidar_points`` {``lidar_path`` (absolute),
  ``lidar2ego`` (4x4), ``num_pts_feats``}, ``images`` {camera: ``img_path``, ``cam2img`` (3x3),
  ``lidar2cam`` (4x4, OpenCV camera frame), ``height``, ``width``}, ``cam_instances`` {} and
  ``instances``: ``bbox_3d`` (x, y, z, l, w, h, yaw) LiDAR frame, z at the box centre (the
  converter's ``origin=(0.5, 0.5, 0.5)``), ``bbox_label_3d``, ``bbox_3d_isvalid`` (True),
  ``velocity`` (vx, vy) LiDAR frame, NaN when unknown (mmdetection3d's own convention: its
  dataset sets NaN velocities to 0 when it trains with velocity), ``num_lidar_pts`` counted in
  the sweep, ``num_radar_pts`` 0, plus ``score`` (the pool's confidence; mmdetection3d ignores it).

The file holds plain dicts, lists, str, int, float and bool only. Pickle files run code when
they are loaded: load only infos you trust (this one included, once it has left your machine).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from labelfactory.data.lidar import lidar_format
from labelfactory.export import ExportFormat
from labelfactory.export.pool import Pool, points_in


def _matrix(m: np.ndarray) -> list[list[float]]:
    return np.asarray(m, dtype=np.float64).tolist()


def write(pool: Pool, out_dir: Path) -> list[Path]:
    vocabulary = pool.config.classes.vocabulary_obj()
    data_list = []
    for k, (frame, b) in enumerate(pool):
        counts = points_in(frame, b)
        labels = [vocabulary.index[vocabulary.check(str(c), where=f"frame {frame.frame_id}")] for c in b.classes]
        data_list.append({
            "sample_idx": k,
            "token": frame.frame_id,
            "scene_token": frame.scene_id,
            "timestamp": frame.timestamp / 1e6,
            "ego2global": _matrix(frame.ego2global),
            "lidar_points": {"lidar_path": str(frame.lidar_path), "lidar2ego": _matrix(frame.lidar2ego),
                             "num_pts_feats": lidar_format(frame.lidar_format).dims},
            "images": {c.name: {"img_path": str(c.image_path), "cam2img": _matrix(c.K), "lidar2cam": _matrix(c.lidar2cam),
                                "height": int(c.height), "width": int(c.width)} for c in frame.cameras},
            "instances": [{
                "bbox_3d": b.boxes[i].tolist(), "bbox_label_3d": labels[i], "bbox_3d_isvalid": True,
                "velocity": b.velocity[i].tolist(), "num_lidar_pts": int(counts[i]), "num_radar_pts": 0,
                "score": float(b.scores[i]),
            } for i in range(len(b))],
            "cam_instances": {},
        })
    info = {"metainfo": {"categories": {c: i for i, c in enumerate(vocabulary.classes)}, "dataset": "labelfactory",
                         "info_version": "1.1"}, "data_list": data_list}
    path = out_dir / f"labelfactory_infos_{pool.stage}.pkl"
    with open(path, "wb") as fh:
        pickle.dump(info, fh, protocol=4)
    return [path]


FORMAT = ExportFormat("mmdet3d", write, "mmdetection3d v2 info .pkl (metainfo + data_list)")
