"""The ``folder`` dataset kind: a plain folder of LiDAR sweeps, camera images and one calibration file.

The layout people export from their own rig (``[dataset] kind = "folder"``, ``root`` = the folder)::

    <root>/calib.json                 required, the rig (below)
    <root>/lidar/<frame>.bin          one sweep per frame: float32 point records (see lidar_format)
    <root>/images/<camera>/<frame>.jpg   (or .jpeg / .png) one image per camera and frame
    <root>/poses.json                 optional, per frame: pose, timestamp, scene
    <root>/labels/<frame>.json        optional, GT boxes; when labels/ exists every frame needs a file

``calib.json``::

    {
      "lidar_format": "kitti_bin",          optional; a name of labelfactory.data.lidar.LIDAR_FORMATS
                                             ("kitti_bin": x, y, z, intensity in 0..1; "nuscenes_bin":
                                             x, y, z, intensity in 0..255, ring)
      "lidar_to_ego": [[4x4]],              optional, default identity
      "cameras": [                          at least one
        {"name": "front", "K": [[3x3]] (pixels), "width": 1920, "height": 1080,
         "lidar_to_camera": [[4x4]]}        p_cam = lidar_to_camera @ p_lidar, OpenCV camera frame
      ],                                     (x right, y down, z forward)
      "categories": {"Van": "car", "Sign": null}   optional: label name -> detection class (null:
                                             not a GT object); detection-class names map to themselves
    }

``poses.json``: ``{"<frame>": {"ego_to_world": [[4x4]], "timestamp_us": 0, "scene": "drive-01"}}``,
every key optional (identity pose, timestamp 0, scene = the root folder's name); frames without an
entry take the defaults. ``labels/<frame>.json``: a list of ``{"class": "car", "box": [x, y, z, l,
w, h, yaw]}`` in the box convention of :mod:`labelfactory.geometry.boxes` (lidar frame, z at the
box centre, yaw about +z from +x, radians), with optional ``"velocity": [vx, vy]`` (m/s, lidar
frame) and ``"id"``; ``[]`` for a frame without objects.

Frame ids are the sweep file stems, ordered by scene, timestamp, then id. Every bad input (a
missing or malformed calibration key, a point file whose size is not whole point records, a
missing image, a malformed label) raises :class:`~labelfactory.errors.DataError` naming the file
and the fix. The folder has no 2D annotations.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Literal

import numpy as np

from labelfactory.classes import CLASS_INDEX, CategoryMap
from labelfactory.data.adapters import AdapterKind, DatasetConfig
from labelfactory.data.checks import check_lidar_file, check_unique, fingerprint_of, select_cameras
from labelfactory.data.frame import Camera, Frame, GTBoxes
from labelfactory.data.lidar import LIDAR_FORMATS
from labelfactory.errors import DataError, UnknownClassError
from labelfactory.geometry.boxes import BOX_DIM, count_points_in_boxes

CALIB_FILE = "calib.json"
POSES_FILE = "poses.json"
IMAGE_SUFFIXES: tuple[str, ...] = (".jpg", ".jpeg", ".png")
DEFAULT_LIDAR_FORMAT = "kitti_bin"
_LAYOUT = "see the layout in the docstring of labelfactory/data/folder.py"


class FolderConfig(DatasetConfig):
    """``root``: the folder holding ``calib.json``, ``lidar/`` and ``images/``."""

    kind: Literal["folder"] = "folder"


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{what} not found", where=path, fix=f"write {path.name} ({_LAYOUT})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{what} is not readable JSON: {exc}", where=path, fix=f"fix the file ({_LAYOUT})") from None


def _matrix(value: Any, shape: tuple[int, int], key: str, where: Path) -> np.ndarray:
    try:
        mat = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        mat = None
    if mat is None or mat.shape != shape or not np.all(np.isfinite(mat)):
        raise DataError(f"{key} must be a finite {shape[0]}x{shape[1]} matrix (nested lists), got {value!r}",
                        where=where, fix=f"write {key} as {shape[0]} rows of {shape[1]} numbers")
    return mat


def _require(record: dict, key: str, name: str, where: Path) -> Any:
    if not isinstance(record, dict) or key not in record:
        raise DataError(f"{name} has no {key!r}", where=where, fix=f"add {name}.{key} ({_LAYOUT})")
    return record[key]


class FolderAdapter:
    """Frames of a plain rig-export folder. See the module docstring for the layout."""

    name = "folder"

    def __init__(self, root: str | Path, cameras: list[str] | tuple[str, ...] = (), max_frames: int = 0):
        self._args = (root, list(cameras), max_frames)
        self.root = Path(root).absolute()
        self.calib_path = self.root / CALIB_FILE
        if not self.root.is_dir():
            raise DataError("dataset folder not found", where=self.root, fix="set dataset.root to the exported folder")
        calib = _read_json(self.calib_path, "calibration file")
        if not isinstance(calib, dict):
            raise DataError("the calibration file must hold a JSON object", where=self.calib_path, fix=f"fix the file ({_LAYOUT})")
        self.lidar_format = calib.get("lidar_format", DEFAULT_LIDAR_FORMAT)
        if self.lidar_format not in LIDAR_FORMATS:
            raise DataError(f"lidar_format {self.lidar_format!r} is not a known format", where=self.calib_path,
                            fix=f"set lidar_format to one of {sorted(LIDAR_FORMATS)}")
        self.lidar2ego = _matrix(calib.get("lidar_to_ego", np.eye(4)), (4, 4), "lidar_to_ego", self.calib_path)
        self._cameras = self._read_cameras(calib)
        self.cameras = select_cameras(list(self._cameras), list(cameras), self.calib_path)
        self.categories = self._read_categories(calib.get("categories", {}))
        self._poses = self._read_poses()
        self.labels_dir = self.root / "labels"
        lidar_dir = self.root / "lidar"
        if not lidar_dir.is_dir():
            raise DataError("no lidar/ folder", where=self.root, fix=f"put one <frame>.bin per sweep in lidar/ ({_LAYOUT})")
        ids = check_unique(sorted(p.stem for p in lidar_dir.glob("*.bin")), lidar_dir)
        frames = sorted(ids, key=lambda f: (self._scene(f), self._timestamp(f), f))
        self._frames = frames[:max_frames] if max_frames else frames
        self._known = set(ids)

    def __reduce__(self):  # pickle the arguments, not the parsed files
        return (type(self), self._args)

    # ----------------------------------------------------------------- reading
    def _read_cameras(self, calib: dict) -> dict[str, dict]:
        records = _require(calib, "cameras", "calib", self.calib_path)
        if not isinstance(records, list) or not records:
            raise DataError("cameras must be a non-empty list", where=self.calib_path, fix=f"list every camera ({_LAYOUT})")
        out: dict[str, dict] = {}
        for i, rec in enumerate(records):
            where = f"cameras[{i}]"
            name = str(_require(rec, "name", where, self.calib_path))
            if name in out:
                raise DataError(f"camera {name!r} is listed twice", where=self.calib_path, fix="give every camera its own name")
            size = [_require(rec, key, f"{where} ({name})", self.calib_path) for key in ("width", "height")]
            if not all(isinstance(v, int) and v > 0 for v in size):
                raise DataError(f"{where} ({name}): width/height must be positive integers, got {size}",
                                where=self.calib_path, fix="write the image size in pixels")
            out[name] = {
                "K": _matrix(_require(rec, "K", f"{where} ({name})", self.calib_path), (3, 3), f"{where}.K", self.calib_path),
                "lidar2cam": _matrix(_require(rec, "lidar_to_camera", f"{where} ({name})", self.calib_path), (4, 4),
                                     f"{where}.lidar_to_camera", self.calib_path),
                "width": size[0],
                "height": size[1],
            }
        return out

    def _read_categories(self, names: Any) -> CategoryMap:
        if not isinstance(names, dict) or not all(v is None or v in CLASS_INDEX for v in names.values()):
            raise DataError(f"categories must map label names to a detection class or null, got {names!r}",
                            where=self.calib_path, fix='write e.g. "categories": {"Van": "car", "Sign": null} '
                                                       f"with classes among {', '.join(CLASS_INDEX)}")
        return CategoryMap(self.name, dict(names))

    def _read_poses(self) -> dict[str, dict]:
        path = self.root / POSES_FILE
        if not path.exists():
            return {}
        poses = _read_json(path, "poses file")
        if not isinstance(poses, dict):
            raise DataError("poses must be an object keyed by frame id", where=path, fix=f"fix the file ({_LAYOUT})")
        for frame_id, rec in poses.items():
            if not isinstance(rec, dict):
                raise DataError(f"entry {frame_id!r} is not an object", where=path, fix=f"fix the entry ({_LAYOUT})")
            if "ego_to_world" in rec:
                _matrix(rec["ego_to_world"], (4, 4), f"{frame_id}.ego_to_world", path)
            if not isinstance(rec.get("timestamp_us", 0), int):
                raise DataError(f"{frame_id}.timestamp_us must be an integer (microseconds)", where=path,
                                fix="write the timestamp in integer microseconds")
        return poses

    def _scene(self, frame_id: str) -> str:
        return str(self._poses.get(frame_id, {}).get("scene", self.root.name))

    def _timestamp(self, frame_id: str) -> int:
        return int(self._poses.get(frame_id, {}).get("timestamp_us", 0))

    def _paths(self, frame_id: str) -> dict[str, Path]:
        if frame_id not in self._known:
            raise DataError(f"unknown frame id {frame_id!r}", where=self.root, fix="use an id from list_frames()")
        return {"lidar": self.root / "lidar" / f"{frame_id}.bin", "labels": self.labels_dir / f"{frame_id}.json"}

    def _image(self, camera: str, frame_id: str) -> Path:
        folder = self.root / "images" / camera
        for suffix in IMAGE_SUFFIXES:
            if (path := folder / f"{frame_id}{suffix}").is_file():
                return path
        raise DataError(f"image of camera {camera!r} not found (tried {', '.join(IMAGE_SUFFIXES)})",
                        where=folder / f"{frame_id}{IMAGE_SUFFIXES[0]}",
                        fix=f"copy the image to images/{camera}/{frame_id}.jpg (or .png), or leave the camera out of dataset.cameras")

    # ---------------------------------------------------------------- protocol
    def list_frames(self) -> list[str]:
        return list(self._frames)

    def fingerprint(self, frame_id: str) -> str:
        p = self._paths(frame_id)
        texts = {}
        for key, path in (("calib", self.calib_path), ("poses", self.root / POSES_FILE), ("labels", p["labels"])):
            try:
                texts[key] = hashlib.sha256(path.read_bytes()).hexdigest()
            except OSError:
                texts[key] = None
        folder = self.root / "images"
        images = [folder / c / f"{frame_id}{s}" for c in self.cameras for s in IMAGE_SUFFIXES]
        return fingerprint_of(self.name, {"texts": texts, "cameras": self.cameras}, [p["lidar"], *images])

    def load(self, frame_id: str) -> Frame:
        p = self._paths(frame_id)
        check_lidar_file(p["lidar"], self.lidar_format, fix=f"re-export the sweep as {self.lidar_format} records "
                                                            f"or set lidar_format in {CALIB_FILE}")
        cameras = tuple(
            Camera(name, str(self._image(name, frame_id)), c["K"], c["lidar2cam"], c["width"], c["height"])
            for name in self.cameras
            for c in (self._cameras[name],)
        )
        pose = self._poses.get(frame_id, {})
        frame = Frame(
            frame_id=frame_id,
            scene_id=self._scene(frame_id),
            timestamp=self._timestamp(frame_id),
            lidar_path=str(p["lidar"]),
            lidar_format=self.lidar_format,
            cameras=cameras,
            lidar2ego=self.lidar2ego,
            ego2global=np.asarray(pose.get("ego_to_world", np.eye(4)), dtype=np.float64),
            dataset=self.name,
        )
        if not self.labels_dir.is_dir():
            return frame
        return dataclasses.replace(frame, gt=self._gt(frame_id, p["labels"], frame))

    def annotations_2d(self, frame_id: str) -> list[dict]:
        self._paths(frame_id)
        return []

    def _gt(self, frame_id: str, path: Path, frame: Frame) -> GTBoxes:
        if not path.is_file():
            raise DataError("label file not found (labels/ exists, so every frame needs one)", where=path,
                            fix="write [] for a frame without objects, or remove labels/ for an unlabelled dataset")
        records = _read_json(path, "label file")
        if not isinstance(records, list):
            raise DataError("labels must be a list of objects", where=path, fix=f"write a JSON list ({_LAYOUT})")
        boxes, classes, ids, velocity = [], [], [], []
        for i, rec in enumerate(records):
            where = f"{path} [{i}]"
            name = _require(rec, "class", f"label {i}", path)
            box = np.asarray(_require(rec, "box", f"label {i}", path), dtype=np.float64).reshape(-1)
            if box.shape != (BOX_DIM,) or not np.all(np.isfinite(box)) or not np.all(box[3:6] > 0):
                raise DataError(f"box must be 7 finite numbers (x, y, z, l, w, h, yaw) with l, w, h > 0, got {rec['box']!r}",
                                where=where, fix="write the box in the lidar-frame box convention")
            try:
                cls = self.categories.to_class(str(name))
            except UnknownClassError as exc:
                raise UnknownClassError(exc.message, where=where,
                                        fix=f"map it in calib.json \"categories\", or {exc.fix}") from None
            if cls is None:
                continue
            vel = np.asarray(rec.get("velocity", [np.nan, np.nan]), dtype=np.float64).reshape(-1)
            if vel.shape != (2,):
                raise DataError(f"velocity must be [vx, vy], got {rec['velocity']!r}", where=where, fix="write two numbers (m/s)")
            boxes.append(box)
            classes.append(cls)
            ids.append(str(rec.get("id", f"{frame_id}:{i}")))
            velocity.append(vel)
        if not boxes:
            return GTBoxes.empty()
        boxes_arr = np.stack(boxes)
        return GTBoxes(boxes=boxes_arr, classes=np.array(classes, dtype=object),
                       num_points=count_points_in_boxes(frame.points(), boxes_arr),
                       ids=np.array(ids, dtype=object), velocity=np.stack(velocity))


ADAPTER = AdapterKind("folder", FolderConfig, lambda c: FolderAdapter(c.root, c.cameras, c.max_frames), CategoryMap("folder"))
