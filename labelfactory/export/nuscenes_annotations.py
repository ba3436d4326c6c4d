"""``nuscenes-annotations``: the pool as the nuScenes v1.0 annotation tables.

Writes ``sample_annotation.json``, ``instance.json``, ``category.json`` and ``attribute.json``: put
them into a copy of the dataset's table folder (replacing those four; ``scene``, ``sample``, ``sample_data``,
``calibrated_sensor``, ``ego_pose`` and ``sensor`` stay the dataset's) and any nuScenes-table based
trainer, or ``[dataset] kind = "nuscenes"``, reads the pool as the dataset's annotations.

* ``sample_annotation``: one record per pool row, ``sample_token`` = frame id, ``translation``
  (global box centre), ``size`` (w, l, h), ``rotation`` (w, x, y, z) from the frame's poses
  (:func:`labelfactory.eval.export.lidar_to_global`), ``num_lidar_pts`` counted in the frame's
  sweep, ``num_radar_pts`` 0, ``visibility_token`` "", one attribute per row from the row's global
  speed (:func:`labelfactory.eval.export.default_attributes`: unknown velocity gives the class's
  most frequent attribute), none for traffic cones and barriers (classes without attributes).
* The pool has no tracks: every row is its own ``instance`` (``nbr_annotations`` 1) and
  ``prev``/``next`` are "", so the tables carry no velocity (nuScenes derives it from tracks;
  readers see it as unknown).
* ``category``: one record per detection class, named :data:`EXPORT_CATEGORIES` (a category
  that :data:`labelfactory.data.nuscenes.NUSCENES_CATEGORIES` maps back to that class).
* ``attribute``: the 8 nuScenes attributes (:data:`labelfactory.eval.constants.ATTRIBUTE_NAMES`).

Tokens are 32 hex digits, deterministic in (stage, row id).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from labelfactory.classes import CLASSES
from labelfactory.eval.constants import ATTRIBUTE_NAMES, TP_EXCLUSIONS
from labelfactory.eval.export import default_attributes, lidar_to_global
from labelfactory.export import NUSCENES_KINDS, ExportFormat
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
    attributes = [{"token": token("attribute", a), "name": a, "description": f"nuScenes attribute {a}"}
                  for a in ATTRIBUTE_NAMES]
    annotations, instances = [], []
    for frame, b in pool:
        translation, size, rotation, vel = lidar_to_global(b.boxes, b.velocity, frame.lidar2ego, frame.ego2global)
        counts = points_in(frame, b)
        attrs = default_attributes(b.classes.astype(str), vel)
        for i, row_id in enumerate(b.ids):
            no_attr = "attr_err" in TP_EXCLUSIONS.get(str(b.classes[i]), ())
            ann, inst = token(pool.stage, "annotation", str(row_id)), token(pool.stage, "instance", str(row_id))
            annotations.append({
                "token": ann, "sample_token": frame.frame_id, "instance_token": inst, "visibility_token": "",
                "attribute_tokens": [] if no_attr else [token("attribute", str(attrs[i]))],
                "translation": translation[i].tolist(), "size": size[i].tolist(),
                "rotation": rotation[i].tolist(), "prev": "", "next": "", "num_lidar_pts": int(counts[i]),
                "num_radar_pts": 0,
            })
            instances.append({"token": inst, "category_token": token("category", str(b.classes[i])),
                              "nbr_annotations": 1, "first_annotation_token": ann, "last_annotation_token": ann})
    paths = []
    tables = (("sample_annotation", annotations), ("instance", instances), ("category", categories),
              ("attribute", attributes))
    for name, records in tables:
        path = out_dir / f"{name}.json"
        path.write_text(json.dumps(records, indent=0, allow_nan=False))
        paths.append(path)
    return paths


FORMAT = ExportFormat("nuscenes-annotations", write, "nuScenes v1.0 sample_annotation, instance, category, attribute",
                      dataset_kinds=NUSCENES_KINDS)
