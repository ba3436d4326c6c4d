"""GT of nuScenes samples read from the tables the way the devkit's ``load_gt`` reads them.

:func:`load_table_gt` returns GLOBAL-frame :class:`~labelfactory.eval.boxes.EvalBoxes` of the
given samples and their bicycle racks, operation by operation as nuscenes-devkit 1.2.0:

* boxes: the sample's annotations in ``sample_annotation.json`` order whose category maps to a
  detection class (``labelfactory.data.nuscenes.NUSCENES_CATEGORIES``); ``translation``, ``size``
  (w, l, h) and ``rotation`` as stored, yaw = ``quaternion_yaw``;
* velocity: ``NuScenes.box_velocity`` ``[:2]`` (global, m/s): ``(last - first) / dt`` over the
  previous / next annotation, ``dt = 1e-6 * t_last - 1e-6 * t_first`` (this order), NaN for an
  isolated annotation or ``dt`` above 1.5 s (3 s when centred);
* attribute: '' without ``attribute_tokens``, the attribute's name with one, an error with more;
* ``num_pts = num_lidar_pts + num_radar_pts``;
* ``ego_translation``: centre minus the ``ego_pose`` translation of the sample's LIDAR_TOP keyframe;
* bike racks: ``static_object.bicycle_rack`` annotations as ``(x, y, z, l, w, h, yaw)`` boxes.

The ingest run stores GT in the LiDAR frame as float32; scoring the tables' float64 global boxes
is what makes ``labelfactory eval`` equal to the devkit to the last bits.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Sequence

import numpy as np

from labelfactory.errors import DataError
from labelfactory.eval.boxes import EvalBoxes
from labelfactory.geometry.rotations import quaternion_yaw

#: ``NuScenes.box_velocity``'s ``max_time_diff`` (seconds), doubled for centred differences.
MAX_TIME_DIFF_S = 1.5
BIKE_RACK_CATEGORY = "static_object.bicycle_rack"
_TABLES = ("sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "sample_annotation", "instance",
           "category", "attribute")


def _read(table_dir: Path, name: str) -> list[dict]:
    path = table_dir / f"{name}.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"nuScenes table {name}.json not found (the devkit's GT needs it)", where=path,
                        fix="copy the full table folder of this nuScenes version") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"not valid JSON: {exc}", where=path, fix="re-copy the table") from None


def _box_velocity(ann: dict, anns: dict[str, dict], timestamps: dict[str, int]) -> list[float]:
    """``NuScenes.box_velocity(token)[:2]`` with the devkit's operation order."""
    has_prev, has_next = ann["prev"] != "", ann["next"] != ""
    if not has_prev and not has_next:
        return [np.nan, np.nan]
    first = anns[ann["prev"]] if has_prev else ann
    last = anns[ann["next"]] if has_next else ann
    time_diff = 1e-6 * timestamps[last["sample_token"]] - 1e-6 * timestamps[first["sample_token"]]
    max_time_diff = MAX_TIME_DIFF_S * 2 if has_prev and has_next else MAX_TIME_DIFF_S
    if time_diff > max_time_diff:
        return [np.nan, np.nan]
    velocity = (np.array(last["translation"]) - np.array(first["translation"])) / time_diff
    return velocity[:2].tolist()


def annotation_boxes(records: Sequence[dict]) -> np.ndarray:
    """Annotations (``translation``, ``size`` (w, l, h), ``rotation`` (w, x, y, z)) as ``(K, 7)``
    ``(x, y, z, l, w, h, yaw)`` boxes, yaw = ``quaternion_yaw``."""
    wlh = np.array([r["size"] for r in records], dtype=np.float64).reshape(-1, 3)
    yaw = quaternion_yaw(np.array([r["rotation"] for r in records], dtype=np.float64))
    centre = np.array([r["translation"] for r in records], dtype=np.float64).reshape(-1, 3)
    return np.concatenate([centre, wlh[:, [1, 0, 2]], yaw[:, None]], axis=1)


def load_table_gt(table_dir: str | Path, sample_tokens: Sequence[str]) -> tuple[EvalBoxes, dict[str, np.ndarray], list[str]]:
    """GT boxes of ``sample_tokens`` from ``<root>/<version>/``, the bike racks per sample
    (``(K, 7)`` boxes) and the samples in ``sample.json`` order (the order in which the devkit's
    custom-split path loads GT and predictions); see the module docstring."""
    from labelfactory.data.nuscenes import NUSCENES_CATEGORIES

    table_dir = Path(table_dir)
    t = {name: _read(table_dir, name) for name in _TABLES}
    where = table_dir / "sample_annotation.json"
    try:
        samples = {s["token"]: s for s in t["sample"]}
        category = {c["token"]: c["name"] for c in t["category"]}
        instance_category = {i["token"]: category[i["category_token"]] for i in t["instance"]}
        attribute = {a["token"]: a["name"] for a in t["attribute"]}
        anns = {a["token"]: a for a in t["sample_annotation"]}
        sample_anns: dict[str, list[dict]] = defaultdict(list)
        for a in t["sample_annotation"]:
            sample_anns[a["sample_token"]].append(a)
        channel = {s["token"]: s["channel"] for s in t["sensor"]}
        sensor_channel = {c["token"]: channel[c["sensor_token"]] for c in t["calibrated_sensor"]}
        lidar_pose = {sd["sample_token"]: sd["ego_pose_token"] for sd in t["sample_data"]
                      if sd["is_key_frame"] and sensor_channel[sd["calibrated_sensor_token"]] == "LIDAR_TOP"}
        ego = {p["token"]: p["translation"] for p in t["ego_pose"]}
    except KeyError as exc:
        raise DataError(f"a table record misses field {exc}", where=table_dir,
                        fix="the tables do not follow the nuScenes v1.0 schema") from None
    timestamps = {k: s["timestamp"] for k, s in samples.items()}
    wanted = set(sample_tokens)
    order = [s["token"] for s in t["sample"] if s["token"] in wanted]
    records, racks = [], {}
    for token in order + sorted(wanted - set(order)):
        if token not in samples or token not in lidar_pose:
            raise DataError(f"sample {token!r} (a frame of the run) has no LIDAR_TOP keyframe in these tables",
                            where=table_dir / "sample.json", fix="evaluate the run against the dataset it ingested")
        ego_t = ego[lidar_pose[token]]
        rack_rows = []
        for a in sample_anns.get(token, []):
            cat = instance_category[a["instance_token"]]
            if cat == BIKE_RACK_CATEGORY:
                rack_rows.append(a)
            name = NUSCENES_CATEGORIES.to_class(cat)
            if name is None:
                continue
            if len(a["attribute_tokens"]) > 1:
                raise DataError(f"annotation {a['token']} has {len(a['attribute_tokens'])} attributes, the devkit "
                                "allows at most one", where=where, fix="keep one attribute per annotation")
            records.append({
                "sample_token": token, "translation": a["translation"], "size": a["size"], "rotation": a["rotation"],
                "velocity": _box_velocity(a, anns, timestamps), "detection_name": name,
                "attribute_name": attribute[a["attribute_tokens"][0]] if a["attribute_tokens"] else "",
                "num_pts": a["num_lidar_pts"] + a["num_radar_pts"],
                "ego_translation": [a["translation"][i] - ego_t[i] for i in range(3)],
            })
        if rack_rows:
            racks[token] = annotation_boxes(rack_rows)
    return EvalBoxes.from_records(records, source=str(where)), racks, order
