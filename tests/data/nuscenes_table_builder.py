"""Build an official-layout nuScenes v1.0 table set from the real mmdetection3d demo frame.

The inverse of both adapters' conversions: lidar-frame boxes go to the GLOBAL frame with
``size = (w, l, h)`` and (w, x, y, z) quaternions, camera ego poses are solved from the stored
``lidar2cam``, and each annotation with a known velocity gets a previous and a next annotation
(in neighbour keyframes ``dt`` seconds away) displaced by ``-dt * v`` / ``+dt * v`` in the global
frame, so ``box_velocity`` has a track to differentiate. Each annotation carries the attribute
the info adapter reads for its box (``attribute.json`` holds mmdetection3d's attribute names).
Loading the result with the nuScenes adapter must reproduce the info adapter's frame.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labelfactory.data.checks import read_image_size
from labelfactory.data.nuscenes import NUSCENES_CAMERAS
from labelfactory.data.nuscenes_info import MMDET3D_ATTRIBUTES, NuScenesInfoAdapter
from labelfactory.geometry.rotations import matrix_to_quaternion
from labelfactory.geometry.boxes import rotation_z

#: detection class -> a nuScenes category of it; label -1 (not a detection class) -> an ignored one.
CATEGORY_OF = {
    "car": "vehicle.car", "truck": "vehicle.truck", "trailer": "vehicle.trailer", "bus": "vehicle.bus.rigid",
    "construction_vehicle": "vehicle.construction", "bicycle": "vehicle.bicycle", "motorcycle": "vehicle.motorcycle",
    "pedestrian": "human.pedestrian.adult", "traffic_cone": "movable_object.trafficcone",
    "barrier": "movable_object.barrier", None: "movable_object.pushable_pullable",
}


@dataclass(frozen=True)
class BuiltTables:
    root: Path
    version: str
    samples: tuple[str, str, str]  # (previous, current, next) sample tokens; current = the info token

    @property
    def table_dir(self) -> Path:
        return self.root / self.version


def token(*parts: object) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def _pose_record(tok: str, T: np.ndarray, **extra) -> dict:
    return {"token": tok, "translation": T[:3, 3].tolist(), "rotation": matrix_to_quaternion(T[:3, :3]).tolist(), **extra}


def write_tables(table_dir: Path, tables: dict[str, list[dict]]) -> None:
    table_dir.mkdir(parents=True, exist_ok=True)
    for name, records in tables.items():
        (table_dir / f"{name}.json").write_text(json.dumps(records, indent=0))


def read_table(table_dir: Path, name: str) -> list[dict]:
    return json.loads((table_dir / f"{name}.json").read_text())


def build_tables(info_dir: Path, root: Path, version: str = "v1.0-mini", dt: float = 0.5) -> BuiltTables:
    """Write ``root/<version>/*.json`` and ``root/samples/<CHANNEL>/*`` from the demo frame in ``info_dir``."""
    pkl = next(info_dir.glob("*.pkl"))
    info = pickle.loads(pkl.read_bytes())
    entry = info["data_list"][0]
    label_name = {v: k for k, v in info["metainfo"]["categories"].items()} | {-1: None}
    ego2global = np.asarray(entry["ego2global"])
    lidar2ego = np.asarray(entry["lidar_points"]["lidar2ego"])
    lidar2global = ego2global @ lidar2ego
    t0 = int(round(entry["timestamp"] * 1e6))
    step = int(round(dt * 1e6))
    sample_tokens = (token("sample", -1), entry["token"], token("sample", 1))
    scene_tok, log_tok = token("scene"), token("log")

    sensors, calibs, egos, sample_data = [], [], [], []
    channels = {"LIDAR_TOP": entry["lidar_points"]} | {c: entry["images"][c] for c in NUSCENES_CAMERAS}
    for ch, rec in channels.items():
        src = info_dir / (rec.get("lidar_path") or rec["img_path"])
        dst = root / "samples" / ch / src.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
        is_cam = ch != "LIDAR_TOP"
        width, height = read_image_size(src) if is_cam else (0, 0)
        sensors.append({"token": token("sensor", ch), "channel": ch, "modality": "camera" if is_cam else "lidar"})
        if is_cam:
            cam2ego = np.asarray(rec["cam2ego"])
            cam2lidar = np.linalg.inv(np.asarray(rec["lidar2cam"]))
            cam_ego2global = lidar2global @ cam2lidar @ np.linalg.inv(cam2ego)
            stamp = int(round(rec["timestamp"] * 1e6))
        else:
            cam2ego, cam_ego2global, stamp = lidar2ego, ego2global, t0
        calibs.append(_pose_record(token("calib", ch), cam2ego, sensor_token=token("sensor", ch),
                                   camera_intrinsic=np.asarray(rec["cam2img"]).tolist() if is_cam else []))
        egos.append(_pose_record(token("ego", ch), cam_ego2global, timestamp=stamp))
        for k, sample_tok in zip((-1, 0, 1), sample_tokens):
            sample_data.append({
                "token": token("sd", ch, k), "sample_token": sample_tok, "ego_pose_token": token("ego", ch),
                "calibrated_sensor_token": token("calib", ch), "timestamp": stamp + k * step,
                "fileformat": "jpg" if is_cam else "pcd", "is_key_frame": True,
                "height": height, "width": width,
                "filename": f"samples/{ch}/{src.name}", "prev": "", "next": "",
            })

    samples = [{"token": s, "timestamp": t0 + k * step, "scene_token": scene_tok,
                "prev": sample_tokens[k] if k >= 0 else "", "next": sample_tokens[k + 2] if k <= 0 else ""}
               for k, s in zip((-1, 0, 1), sample_tokens)]
    annotations, instances, categories = [], [], {}
    info_gt = NuScenesInfoAdapter(info_dir).load(entry["token"]).gt
    attribute_of = {int(i.rsplit(":", 1)[1]): a for i, a in zip(info_gt.ids, info_gt.attributes) if a}
    R_lg = lidar2global[:3, :3]
    for i, inst in enumerate(entry["instances"]):
        x, y, z, l, w, h, yaw = inst["bbox_3d"]
        centre = lidar2global[:3, :3] @ np.array([x, y, z]) + lidar2global[:3, 3]
        quat = matrix_to_quaternion(R_lg @ rotation_z(np.array(yaw)))
        cat = CATEGORY_OF[label_name[inst["bbox_label_3d"]]]
        categories.setdefault(cat, {"token": token("category", cat), "name": cat, "description": ""})
        v_lidar = np.asarray(inst["velocity"], dtype=np.float64)
        tracked = bool(np.all(np.isfinite(v_lidar)))
        # the adapter returns (R_lg^T @ (vx, vy, 0))[:2]: solve that 2x2 system for the global (vx, vy)
        v_global = np.append(np.linalg.solve(R_lg.T[:2, :2], v_lidar), 0.0) if tracked else np.zeros(3)
        steps = (-1, 0, 1) if tracked else (0,)
        ann_tokens = [token("ann", i, k) for k in steps]
        for j, k in enumerate(steps):
            annotations.append({
                "token": ann_tokens[j], "sample_token": sample_tokens[k + 1], "instance_token": token("inst", i),
                "visibility_token": "4",
                "attribute_tokens": [token("attribute", attribute_of[i])] if i in attribute_of else [],
                "translation": (centre + k * dt * v_global).tolist(), "size": [w, l, h], "rotation": quat.tolist(),
                "prev": ann_tokens[j - 1] if j > 0 else "", "next": ann_tokens[j + 1] if j + 1 < len(steps) else "",
                "num_lidar_pts": int(inst["num_lidar_pts"]), "num_radar_pts": int(inst["num_radar_pts"]),
            })
        instances.append({"token": token("inst", i), "category_token": token("category", cat),
                          "nbr_annotations": len(steps), "first_annotation_token": ann_tokens[0],
                          "last_annotation_token": ann_tokens[-1]})
    # devkit order: a sample's annotations in table order; keep the current sample's in info order
    annotations.sort(key=lambda a: sample_tokens.index(a["sample_token"]))

    write_tables(root / version, {
        "scene": [{"token": scene_tok, "name": "scene-0061", "description": "real demo frame", "log_token": log_tok,
                   "nbr_samples": 3, "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[2]}],
        "sample": samples,
        "sample_data": sample_data,
        "calibrated_sensor": calibs,
        "ego_pose": egos,
        "sensor": sensors,
        "sample_annotation": annotations,
        "instance": instances,
        "category": list(categories.values()),
        "attribute": [{"token": token("attribute", a), "name": a, "description": ""} for a in MMDET3D_ATTRIBUTES[:-1]],
        "visibility": [{"token": str(k), "level": lvl, "description": ""}
                       for k, lvl in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), start=1)],
        "log": [{"token": log_tok, "logfile": pkl.stem, "vehicle": "n015", "date_captured": "2018-07-24",
                 "location": "singapore-onenorth"}],
        "map": [],
    })
    return BuiltTables(root, version, sample_tokens)
