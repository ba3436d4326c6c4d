"""``nuscenes-annotations``: the pool as the nuScenes v1.0 annotation tables.

Writes ``sample_annotation.json``, ``instance.json`` and ``category.json``: put them into a copy
of the dataset's table folder (replacing those three; ``scene``, ``sample``, ``sample_data``,
``calibrated_sensor``, ``ego_pose`` and ``sensor`` stay the dataset's) and any nuScenes-table based
trainer, or ``[dataset] kind = "nuscenes"``, reads the pool as the dataset's annotations.

* ``sample_annotation``: one record per pool row, ``sample_token`` = frame id, ``translation``
  (global box centre), ``size`` (w, l, h), ``rotation`` (w, x, y, z) from the frame's poses
  (:func:`labelfactory.eval.export.lidar_to_global`), ``num_lidar_pts`` counted in the frame's
  sweep, ``num_radar_pts`` 0, no attributes, ``visibility_token`` "".
* The pool has no tracks: every row is its own ``instance`` (``nbr_annotations`` 1) and
  ``prev``/``next`` are "", so the tables carry no velocity (nuScenes derives it from tracks;
  readers see it as unknown).
* ``category``: one record per detection class, named :data:`EXPORT_CATEGORIES` (a category
  that :data:`labelfactory.data.nuscenes.NUSCENES_CATEGORIES` maps back to that class).

Tokens are 32 hex digits, deterministic in (stage, row id).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from labelfactory.classes import CLASSES
from labelfactory.eval.export import lidar_to_global
from labelfactory.export import ExportFormat
from labelfactory.export.pool import Pool, points_in

#: detection class -> the nuScenes category its rows are written under.
EXPORT_CATEGORIES: dict[str, str] = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "construction_vehicle": "vehicle.construction",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "barrier": "movable_object.barrier",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "pedestrian": "human.pedestrian.adult",
    "traffic_cone": "movable_object.trafficcone",
}


def token(*parts: str) -> str:
    """A nuScenes-style token (32 hex digits) of ``parts``."""
    return hashlib.md5(":".join(parts).encode()).hexdigest()


def write(pool: Pool, out_dir: Path) -> list[Path]:
    categories = [{"token": token("category", c), "name": EXPORT_CATEGORIES[c],
                   "description": f"labelfactory detection class {c}"} for c in CLASSES]
    annotations, instances = [], []
    for frame, b in pool:
        translation, size, rotation, _ = lidar_to_global(b.boxes, None, frame.lidar2ego, frame.ego2global)
        counts = points_in(frame, b)
        for i, row_id in enumerate(b.ids):
            ann, inst = token(pool.stage, "annotation", str(row_id)), token(pool.stage, "instance", str(row_id))
            annotations.append({
                "token": ann, "sample_token": frame.frame_id, "instance_token": inst, "visibility_token": "",
                "attribute_tokens": [], "translation": translation[i].tolist(), "size": size[i].tolist(),
                "rotation": rotation[i].tolist(), "prev": "", "next": "", "num_lidar_pts": int(counts[i]),
                "num_radar_pts": 0,
            })
            instances.append({"token": inst, "category_token": token("category", str(b.classes[i])),
                              "nbr_annotations": 1, "first_annotation_token": ann, "last_annotation_token": ann})
    paths = []
    for name, records in (("sample_annotation", annotations), ("instance", instances), ("category", categories)):
        path = out_dir / f"{name}.json"
        path.write_text(json.dumps(records, indent=0, allow_nan=False))
        paths.append(path)
    return paths


FORMAT = ExportFormat("nuscenes-annotations", write, "nuScenes v1.0 sample_annotation / instance / category tables")
