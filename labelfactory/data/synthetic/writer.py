"""Write scenes in the official nuScenes v1.0 layout.

``<root>/<version>/{category, attribute, visibility, instance, sensor, calibrated_sensor,
ego_pose, log, scene, sample, sample_data, sample_annotation, map}.json`` with the official fields,
``<root>/samples/LIDAR_TOP/*.pcd.bin`` (float32 x 5: x, y, z, intensity, ring, LIDAR frame),
``<root>/samples/CAM_*/*.jpg``, optionally the non-keyframe 20 Hz LiDAR sweeps
``<root>/sweeps/LIDAR_TOP/*.pcd.bin`` (``sample_data`` rows with ``is_key_frame = false``, chained
by ``prev`` / ``next`` with the keyframes in time order) and ``<root>/maps/`` (one blank semantic-prior mask: the synthetic
world has no map prior). Tokens are md5 hex digests of (seed, table, key), so the same seed gives
the same tables byte for byte. Sensor files are written as frames come; the tables are written
last, each atomically, so an interrupted run leaves no table folder that looks complete.

Units and frames as in nuScenes: timestamps in microseconds, translations in metres,
rotations (w, x, y, z) quaternions, ``ego_pose`` ego -> GLOBAL, ``calibrated_sensor`` sensor ->
ego, ``sample_annotation`` boxes GLOBAL with ``size = (w, l, h)``.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import cv2
import numpy as np

from labelfactory.classes import CLASSES
from labelfactory.data.synthetic.cameras import Rig
from labelfactory.data.synthetic.catalog import (
    CLASS_SPECS, NUSCENES_ATTRIBUTES, NUSCENES_CATEGORIES, NUSCENES_VISIBILITY,
)
from labelfactory.geometry.rotations import matrix_to_quaternion
from labelfactory.errors import DataError
from labelfactory.imageio import write_image

LIDAR = "LIDAR_TOP"
#: 2018-08-01 00:00:00 UTC in microseconds: the first scene's first keyframe.
BASE_TIMESTAMP = 1_533_081_600_000_000
SCENE_SPACING_US = 600_000_000  # 10 min between scene starts
JPEG_QUALITY = 90
MAP_FILE = "maps/synthetic-blank.png"
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")


def yaw_quaternion(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by ``yaw`` radians about +z."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _chain(records: list[dict]) -> None:
    """Set ``prev`` / ``next`` of consecutive records."""
    for prev, nxt in zip(records, records[1:]):
        prev["next"], nxt["prev"] = nxt["token"], prev["token"]


class NuScenesWriter:
    """Accumulates the tables of all scenes and writes the sensor files of each sample."""

    def __init__(self, root: Path, version: str, seed: int, rig: Rig):
        self.root, self.version, self.seed, self.rig = Path(root), version, int(seed), rig
        self.tables: dict[str, list[dict]] = {name: [] for name in TABLES}
        self.category = {}
        for name, index, description in NUSCENES_CATEGORIES:
            self.category[name] = self.token("category", name)
            self.tables["category"].append({"token": self.category[name], "name": name, "description": description,
                                            "index": index})
        self.attribute = {}
        for name, description in NUSCENES_ATTRIBUTES:
            self.attribute[name] = self.token("attribute", name)
            self.tables["attribute"].append({"token": self.attribute[name], "name": name, "description": description})
        self.tables["visibility"] = [{"token": t, "level": lvl, "description": d} for t, lvl, d, _ in NUSCENES_VISIBILITY]
        self.sensor = {}
        for channel in (LIDAR, *(c.channel for c in rig.cameras)):
            self.sensor[channel] = self.token("sensor", channel)
            self.tables["sensor"].append({"token": self.sensor[channel], "channel": channel,
                                          "modality": "lidar" if channel == LIDAR else "camera"})
        for channel in self.sensor:
            folder = self.root / "samples" / channel
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise DataError(f"cannot create the dataset folder: {exc}", where=folder,
                                fix="choose an output folder you can write to") from None

    def token(self, *key: object) -> str:
        return hashlib.md5("/".join(map(str, (self.seed, *key))).encode()).hexdigest()

    # ---------------------------------------------------------------------------- scenes
    def begin_scene(self, index: int, description: str) -> None:
        """Start scene ``index``: log, calibrated sensors; samples follow via :meth:`add_sample`."""
        self.scene_index = index
        self.scene_start = BASE_TIMESTAMP + index * SCENE_SPACING_US
        clock = (self.scene_start - BASE_TIMESTAMP) // 1_000_000
        self.logfile = f"synth{self.seed}-2018-08-01-{clock // 3600:02d}-{clock // 60 % 60:02d}-{clock % 60:02d}+0000"
        self.log_token = self.token("log", index)
        self.tables["log"].append({"token": self.log_token, "logfile": self.logfile, "vehicle": "synthetic",
                                   "date_captured": "2018-08-01", "location": "synthetic-city"})
        self.calib = {LIDAR: self.token("calibrated_sensor", index, LIDAR)}
        self.tables["calibrated_sensor"].append({
            "token": self.calib[LIDAR], "sensor_token": self.sensor[LIDAR],
            "translation": list(self.rig.lidar_translation), "rotation": list(self.rig.lidar_rotation),
            "camera_intrinsic": []})
        for cam in self.rig.cameras:
            self.calib[cam.channel] = self.token("calibrated_sensor", index, cam.channel)
            self.tables["calibrated_sensor"].append({
                "token": self.calib[cam.channel], "sensor_token": self.sensor[cam.channel],
                "translation": list(cam.translation), "rotation": list(cam.rotation),
                "camera_intrinsic": cam.K.tolist()})
        self.scene_token = self.token("scene", index)
        self.scene = {"token": self.scene_token, "log_token": self.log_token, "nbr_samples": 0, "first_sample_token": "",
                      "last_sample_token": "", "name": f"scene-{index + 1:04d}", "description": description}
        self.samples: list[dict] = []
        self.sample_data: dict[str, list[dict]] = {ch: [] for ch in self.sensor}
        self.tracks: dict[int, list[dict]] = {}
        self.track_class: dict[int, int] = {}

    def add_sample(self, k: int, ego2global: np.ndarray, points: np.ndarray, images: dict[str, np.ndarray],
                   annotations: list[dict]) -> None:
        """Keyframe ``k`` of the current scene.

        ``points`` (P, 5) float32 LIDAR frame; ``images`` channel -> BGR uint8; ``annotations``
        dicts with ``actor`` (int), ``cls`` (class index), ``box`` GLOBAL (x, y, z, l, w, h, yaw),
        ``num_lidar_pts``, ``visibility`` (fraction in [0, 1]) and ``attribute`` (name or None).
        """
        ts = self.scene_start + k * 500_000
        sample_token = self.token("sample", self.scene_index, k)
        self.samples.append({"token": sample_token, "timestamp": ts, "prev": "", "next": "",
                             "scene_token": self.scene_token})
        pose = {"translation": ego2global[:3, 3].tolist(), "rotation": matrix_to_quaternion(ego2global[:3, :3]).tolist()}
        for channel in self.sensor:
            is_lidar = channel == LIDAR
            ext = "pcd.bin" if is_lidar else "jpg"
            filename = f"samples/{channel}/{self.logfile}__{channel}__{ts}.{ext}"
            path = self.root / filename
            if is_lidar:
                np.ascontiguousarray(points, dtype=np.float32).tofile(path)
                height = width = 0
            else:
                ok, data = cv2.imencode(".jpg", images[channel], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                if not ok:
                    raise DataError("JPEG encoding failed", where=path, fix="check the image size and OpenCV build")
                path.write_bytes(data.tobytes())
                height, width = images[channel].shape[:2]
            sd_token = self.token("sample_data", self.scene_index, k, channel)
            ego_token = self.token("ego_pose", self.scene_index, k, channel)
            self.tables["ego_pose"].append({"token": ego_token, "timestamp": ts, **pose})
            self.sample_data[channel].append({
                "token": sd_token, "sample_token": sample_token, "ego_pose_token": ego_token,
                "calibrated_sensor_token": self.calib[channel], "timestamp": ts, "fileformat": "pcd" if is_lidar else "jpg",
                "is_key_frame": True, "height": height, "width": width, "filename": filename, "prev": "", "next": ""})
        for ann in annotations:
            box = ann["box"]
            record = {
                "token": self.token("sample_annotation", self.scene_index, k, ann["actor"]),
                "sample_token": sample_token,
                "instance_token": self.token("instance", self.scene_index, ann["actor"]),
                "visibility_token": _visibility_token(ann["visibility"]),
                "attribute_tokens": [self.attribute[ann["attribute"]]] if ann["attribute"] else [],
                "translation": [float(box[0]), float(box[1]), float(box[2])],
                "size": [float(box[4]), float(box[3]), float(box[5])],
                "rotation": yaw_quaternion(float(box[6])),
                "prev": "", "next": "",
                "num_lidar_pts": int(ann["num_lidar_pts"]),
                "num_radar_pts": 0,
            }
            self.tracks.setdefault(ann["actor"], []).append(record)
            self.track_class[ann["actor"]] = ann["cls"]
            self.tables["sample_annotation"].append(record)

    def add_sweep(self, k: int, j: int, ego2global: np.ndarray, points: np.ndarray) -> None:
        """Non-keyframe LiDAR sweep ``j`` (1 .. 9) after keyframe ``k - 1`` of the current scene, 50 ms
        apart; call it before :meth:`add_sample` of keyframe ``k``. ``points`` (P, 5) float32 LIDAR frame."""
        ts = self.scene_start + (k - 1) * 500_000 + j * 50_000
        filename = f"sweeps/{LIDAR}/{self.logfile}__{LIDAR}__{ts}.pcd.bin"
        path = self.root / filename
        path.parent.mkdir(parents=True, exist_ok=True)
        np.ascontiguousarray(points, dtype=np.float32).tofile(path)
        ego_token = self.token("ego_pose", self.scene_index, k, LIDAR, "sweep", j)
        self.tables["ego_pose"].append({"token": ego_token, "timestamp": ts, "translation": ego2global[:3, 3].tolist(),
                                        "rotation": matrix_to_quaternion(ego2global[:3, :3]).tolist()})
        self.sample_data[LIDAR].append({
            "token": self.token("sample_data", self.scene_index, k, LIDAR, "sweep", j),
            "sample_token": self.token("sample", self.scene_index, k), "ego_pose_token": ego_token,
            "calibrated_sensor_token": self.calib[LIDAR], "timestamp": ts, "fileformat": "pcd", "is_key_frame": False,
            "height": 0, "width": 0, "filename": filename, "prev": "", "next": ""})

    def end_scene(self) -> None:
        _chain(self.samples)
        for records in self.sample_data.values():
            _chain(records)
            self.tables["sample_data"].extend(records)
        self.tables["sample"].extend(self.samples)
        self.scene.update(nbr_samples=len(self.samples), first_sample_token=self.samples[0]["token"],
                          last_sample_token=self.samples[-1]["token"])
        self.tables["scene"].append(self.scene)
        for actor in sorted(self.tracks):
            track = self.tracks[actor]
            _chain(track)
            category = CLASS_SPECS[CLASSES[self.track_class[actor]]].category
            self.tables["instance"].append({
                "token": track[0]["instance_token"], "category_token": self.category[category],
                "nbr_annotations": len(track), "first_annotation_token": track[0]["token"],
                "last_annotation_token": track[-1]["token"]})

    # ---------------------------------------------------------------------------- output
    def finish(self) -> Path:
        """Write the map mask and every table; returns the table folder."""
        (self.root / "maps").mkdir(parents=True, exist_ok=True)
        write_image(self.root / MAP_FILE, np.zeros((16, 16), dtype=np.uint8))
        self.tables["map"] = [{"token": self.token("map"), "log_tokens": [r["token"] for r in self.tables["log"]],
                               "category": "semantic_prior", "filename": MAP_FILE}]
        table_dir = self.root / self.version
        table_dir.mkdir(parents=True, exist_ok=True)
        for name in TABLES:
            path = table_dir / f"{name}.json"
            tmp = path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(self.tables[name], indent=0))
            os.replace(tmp, path)
        return table_dir


def _visibility_token(fraction: float) -> str:
    for token, _, _, upper in NUSCENES_VISIBILITY:
        if fraction <= upper:
            return token
    return NUSCENES_VISIBILITY[-1][0]
