"""Adapter for the official nuScenes v1.0 JSON tables (``<root>/<version>/*.json``).

Frames are the keyframes (``sample`` records) of every scene, ordered by scene name, then
timestamp; the frame id is the sample token. Each frame has the LIDAR_TOP sweep and the camera
keyframes of the same sample. With ``dataset.sweeps = N > 1`` a frame also carries up to N - 1
past LiDAR sweeps: the ``sample_data`` records along ``prev`` from the keyframe's (the devkit's
``from_file_multisweep`` walk: keyframe or not, fewer at the start of a scene), each with its own
calibration and ego pose (:mod:`labelfactory.data.sweeps`); a missing sweep file is an error.

Conversions (devkit semantics, without the devkit):

* GT boxes: ``sample_annotation`` is in the GLOBAL frame, ``size = (w, l, h)``, ``rotation`` a
  quaternion (w, x, y, z). With ``T_lg = ego2global(lidar time) @ lidar2ego`` the centre is
  ``inv(T_lg) @ c`` and the yaw is the heading of ``R_lg^T @ R(q)`` (pyquaternion's
  ``yaw_pitch_roll[0]`` after the devkit's ``box.rotate`` calls), giving ``(x, y, z, l, w, h, yaw)``.
* Cameras: ``lidar2cam = inv(cam2ego) @ inv(ego2global(camera time)) @ ego2global(lidar time) @ lidar2ego``.
* Velocity: ``NuScenes.box_velocity`` (centred difference of the previous/next annotation
  translations, one-sided at track ends, NaN for isolated annotations or a gap > 1.5 s, 3 s
  when centred), then, as mmdetection3d's converter does, ``(vx, vy, 0)`` rotated into the lidar frame.
* Attribute: the name of the annotation's one ``attribute_tokens`` entry in ``attribute.json``, ''
  without one; more than one is an error, as in the devkit's ``load_gt``. ``attribute.json`` may be
  absent when no annotation has an attribute token.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Literal

import numpy as np

from labelfactory.classes import CategoryMap
from labelfactory.data.adapters import AdapterKind, DatasetConfig
from labelfactory.data.checks import check_lidar_file, check_unique, fingerprint_of, read_image_size, select_cameras
from labelfactory.data.frame import Camera, Frame, GTBoxes
from labelfactory.data.sweeps import Sweep, check_sweep_files, sweep_to_keyframe
from labelfactory.geometry.poses import invert_pose, pose_matrix
from labelfactory.geometry.rotations import quaternion_to_matrix, yaw_of
from labelfactory.errors import DataError, UnknownClassError
from labelfactory.geometry.boxes import normalize_yaw

#: Tables the adapter needs; ``attribute`` is read when present (:data:`ATTRIBUTE_TABLE`),
#: ``visibility``, ``log`` and ``map`` are not read.
REQUIRED_TABLES: tuple[str, ...] = (
    "scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor",
    "sample_annotation", "instance", "category",
)
ATTRIBUTE_TABLE = "attribute"
LIDAR_CHANNEL = "LIDAR_TOP"
#: nuScenes camera channels in the devkit's order.
NUSCENES_CAMERAS: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
#: nuScenes category -> detection class (devkit ``category_to_detection_name``); categories the
#: detection benchmark ignores are not GT objects.
NUSCENES_CATEGORIES = CategoryMap(
    "nuscenes",
    {
        "movable_object.barrier": "barrier",
        "vehicle.bicycle": "bicycle",
        "vehicle.bus.bendy": "bus",
        "vehicle.bus.rigid": "bus",
        "vehicle.car": "car",
        "vehicle.construction": "construction_vehicle",
        "vehicle.motorcycle": "motorcycle",
        "human.pedestrian.adult": "pedestrian",
        "human.pedestrian.child": "pedestrian",
        "human.pedestrian.construction_worker": "pedestrian",
        "human.pedestrian.police_officer": "pedestrian",
        "movable_object.trafficcone": "traffic_cone",
        "vehicle.trailer": "trailer",
        "vehicle.truck": "truck",
    },
    ignored_prefixes=(
        "animal",
        "human.pedestrian.personal_mobility",
        "human.pedestrian.stroller",
        "human.pedestrian.wheelchair",
        "movable_object.debris",
        "movable_object.pushable_pullable",
        "static_object.bicycle_rack",
        "vehicle.emergency",
    ),
)
#: ``box_velocity``'s ``max_time_diff`` (seconds); doubled for centred differences.
MAX_VELOCITY_GAP_S = 1.5


class NuScenesAdapter:
    """Frames of a nuScenes v1.0 table set. See the module docstring for the conversions."""

    def __init__(self, root: str | Path, version: str = "v1.0-mini", cameras: list[str] | tuple[str, ...] = (),
                 max_frames: int = 0, name: str = "nuscenes", sweeps: int = 1):
        self.name = name
        self.sweeps = int(sweeps)
        self.root = Path(root).absolute()
        self.version = version
        self._args = (root, version, list(cameras), max_frames, name, self.sweeps)
        self.table_dir = self.root / version
        tables = self._read_tables()
        try:
            self._index(tables)
        except KeyError as exc:
            raise DataError(f"a table record misses field {exc}", where=self.table_dir,
                            fix="the tables do not follow the nuScenes v1.0 schema; re-export them") from None
        self.cameras = select_cameras(self._camera_channels, list(cameras), self.table_dir)
        frames = check_unique(self._frame_order, self.table_dir / "sample.json")
        self._frames = frames[:max_frames] if max_frames else frames

    def __reduce__(self):  # pickle the arguments, not the tables
        return (type(self), self._args)

    # ------------------------------------------------------------------ tables
    def _read_tables(self) -> dict[str, list[dict]]:
        if not self.table_dir.is_dir():
            found = sorted(p.name for p in self.root.glob("v1.0-*")) if self.root.is_dir() else []
            raise DataError(f"nuScenes table folder {self.version!r} not found (found {found})", where=self.table_dir,
                            fix="set dataset.root to the folder holding the version folder and dataset.version to its name")
        tables = {}
        for table in REQUIRED_TABLES:
            tables[table] = self._read_table(self.table_dir / f"{table}.json")
        path = self.table_dir / f"{ATTRIBUTE_TABLE}.json"
        tables[ATTRIBUTE_TABLE] = self._read_table(path) if path.exists() else []
        return tables

    @staticmethod
    def _read_table(path: Path) -> list[dict]:
        try:
            records = json.loads(path.read_text())
        except FileNotFoundError:
            raise DataError(f"nuScenes table {path.name} is missing", where=path,
                            fix="copy the complete table folder of this version") from None
        except (OSError, ValueError) as exc:
            raise DataError(f"nuScenes table unreadable: {exc}", where=path, fix="re-copy the table file") from None
        if not isinstance(records, list):
            raise DataError("nuScenes table must be a JSON list of records", where=path, fix="re-copy the table file")
        return records

    def _index(self, t: dict[str, list[dict]]) -> None:
        """Token lookups, validated category map, keyframes per sample, annotations per sample, frame order."""
        self._samples = {r["token"]: r for r in t["sample"]}
        self._calib = {r["token"]: r for r in t["calibrated_sensor"]}
        self._ego = {r["token"]: r for r in t["ego_pose"]}
        self._ann = {r["token"]: r for r in t["sample_annotation"]}
        self._instance_category = {r["token"]: r["category_token"] for r in t["instance"]}
        self._attribute_name = {r["token"]: r["name"] for r in t[ATTRIBUTE_TABLE]}
        self._index_categories(t["category"])
        self._index_sample_data(t["sensor"], t["sample_data"])
        self._sample_anns: dict[str, list[dict]] = defaultdict(list)
        for ann in t["sample_annotation"]:  # table order, as the devkit's sample['anns']
            if self._instance_category.get(ann["instance_token"]) not in self._category_class:
                raise DataError(f"annotation {ann['token']} has no instance/category record",
                                where=self.table_dir / "sample_annotation.json",
                                fix="re-copy instance.json and category.json with the annotations")
            self._sample_anns[ann["sample_token"]].append(ann)
        self._index_frames(t["scene"], t["sample"])

    def _index_categories(self, categories: list[dict]) -> None:
        """Map every category once, so an unmapped name fails at construction, not mid-run."""
        self._category_name = {r["token"]: r["name"] for r in categories}
        self._category_class: dict[str, str | None] = {}
        for token, name in self._category_name.items():
            try:
                self._category_class[token] = NUSCENES_CATEGORIES.to_class(name)
            except UnknownClassError as exc:
                raise UnknownClassError(exc.message, where=self.table_dir / "category.json", fix=exc.fix) from None

    def _index_sample_data(self, sensors: list[dict], sample_data: list[dict]) -> None:
        sensor = {r["token"]: r for r in sensors}
        channel_of = {tok: sensor[c["sensor_token"]]["channel"] for tok, c in self._calib.items()}
        cams = {s["channel"] for s in sensor.values() if s["modality"] == "camera"}
        self._camera_channels = [c for c in NUSCENES_CAMERAS if c in cams] + sorted(cams - set(NUSCENES_CAMERAS))
        self._sample_data = {sd["token"]: sd for sd in sample_data}
        self._keyframes: dict[str, dict[str, dict]] = defaultdict(dict)
        for sd in sample_data:
            if sd["is_key_frame"]:
                self._keyframes[sd["sample_token"]][channel_of[sd["calibrated_sensor_token"]]] = sd

    def _index_frames(self, scenes: list[dict], samples: list[dict]) -> None:
        self._scene_name = {r["token"]: r["name"] for r in scenes}
        by_scene: dict[str, list[dict]] = defaultdict(list)
        for s in samples:
            if s["scene_token"] not in self._scene_name:
                raise DataError(f"sample {s['token']} refers to unknown scene {s['scene_token']}",
                                where=self.table_dir / "sample.json", fix="re-copy scene.json and sample.json together")
            by_scene[s["scene_token"]].append(s)
        self._frame_order = [
            s["token"]
            for scene in sorted(by_scene, key=lambda tok: self._scene_name[tok])
            for s in sorted(by_scene[scene], key=lambda r: r["timestamp"])
        ]

    # ---------------------------------------------------------------- protocol
    def list_frames(self) -> list[str]:
        return list(self._frames)

    def fingerprint(self, frame_id: str) -> str:
        try:
            return self._fingerprint(frame_id)
        except KeyError as exc:
            raise DataError(f"a table record misses field {exc} (sample {frame_id})", where=self.table_dir,
                            fix="the tables do not follow the nuScenes v1.0 schema; re-export them") from None

    def _fingerprint(self, frame_id: str) -> str:
        sample = self._sample(frame_id)
        sds = [self._keyframes.get(frame_id, {}).get(c) for c in (LIDAR_CHANNEL, *self.cameras)]
        sds = [sd for sd in sds if sd is not None]
        lidar_sd = self._keyframes.get(frame_id, {}).get(LIDAR_CHANNEL)
        sds += self._past_sweeps(lidar_sd, strict=False) if lidar_sd is not None else []
        anns = self._sample_anns.get(frame_id, [])
        neighbours = [self._ann.get(a[k]) for a in anns for k in ("prev", "next") if a[k]]
        records = {
            "sample": sample,
            "cameras": self.cameras,
            "sample_data": sds,
            "calib": [self._calib.get(sd["calibrated_sensor_token"]) for sd in sds],
            "ego": [self._ego.get(sd["ego_pose_token"]) for sd in sds],
            "anns": anns,
            "categories": [self._category_name.get(self._instance_category.get(a["instance_token"], ""), "") for a in anns],
            "attributes": [[self._attribute_name.get(tok, "") for tok in a.get("attribute_tokens", [])] for a in anns],
            "neighbours": [(n["translation"], self._samples.get(n["sample_token"], {}).get("timestamp"))
                           for n in neighbours if n is not None],
        }
        return fingerprint_of(self.name, records, [self.root / sd["filename"] for sd in sds])

    def load(self, frame_id: str) -> Frame:
        sample = self._sample(frame_id)
        sds = self._keyframes.get(frame_id, {})
        where = f"{self.table_dir / 'sample_data.json'} (sample {frame_id})"
        lidar_sd = sds.get(LIDAR_CHANNEL)
        if lidar_sd is None:
            raise DataError(f"sample has no {LIDAR_CHANNEL} keyframe", where=where,
                            fix="re-copy sample_data.json, or drop the sample")
        try:
            lidar_path = self.root / lidar_sd["filename"]
            check_lidar_file(lidar_path, "nuscenes_bin")
            lidar2ego = self._pose(self._calib[lidar_sd["calibrated_sensor_token"]])
            ego2global = self._pose(self._ego[lidar_sd["ego_pose_token"]])
            lidar2global = ego2global @ lidar2ego
            cameras = tuple(self._camera(sds, name, lidar2global, where) for name in self.cameras)
            gt = self._gt(frame_id, lidar2global)
            sweeps = self._sweeps(lidar_sd, lidar2ego, ego2global, where)
        except KeyError as exc:
            raise DataError(f"missing record or field {exc}", where=where,
                            fix="the tables are incomplete or from different versions; re-copy the table folder") from None
        return Frame(
            frame_id=frame_id,
            scene_id=self._scene_name[sample["scene_token"]],
            timestamp=int(lidar_sd["timestamp"]),
            lidar_path=str(lidar_path),
            lidar_format="nuscenes_bin",
            cameras=cameras,
            gt=gt,
            lidar2ego=lidar2ego,
            ego2global=ego2global,
            dataset=self.name,
            nsweeps=self.sweeps,
            sweeps=sweeps,
        )

    def annotations_2d(self, frame_id: str) -> list[dict]:
        """nuScenes v1.0 ships no 2D boxes: always ``[]``."""
        self._sample(frame_id)
        return []

    # ----------------------------------------------------------------- helpers
    def _sample(self, frame_id: str) -> dict:
        try:
            return self._samples[frame_id]
        except KeyError:
            raise DataError(f"unknown frame id {frame_id!r}", where=self.table_dir / "sample.json",
                            fix="use an id from list_frames()") from None

    def _pose(self, record: dict) -> np.ndarray:
        try:
            return pose_matrix(record["translation"], record["rotation"])
        except ValueError as exc:
            raise DataError(f"bad pose in record {record.get('token')}: {exc}", where=self.table_dir,
                            fix="fix the translation (3 floats) / rotation (w, x, y, z quaternion) of the record") from None

    def _past_sweeps(self, lidar_sd: dict, strict: bool = True) -> list[dict]:
        """The ``sample_data`` records of up to ``sweeps - 1`` LiDAR sweeps before ``lidar_sd``, newest
        first, along ``prev`` (keyframe or not, as the devkit walks; fewer where the chain ends). A
        ``prev`` token without a record is an error, or (``strict=False``) the end of the chain."""
        chain, sd = [], lidar_sd
        while len(chain) < self.sweeps - 1 and sd["prev"]:
            if sd["prev"] not in self._sample_data:
                if not strict:
                    break
                raise DataError(f"sample_data {sd['token']} has prev {sd['prev']!r}, which is not in sample_data.json",
                                where=self.table_dir / "sample_data.json",
                                fix="re-copy sample_data.json (with its sweep records), or set dataset.sweeps = 1")
            sd = self._sample_data[sd["prev"]]
            chain.append(sd)
        return chain

    def _sweeps(self, lidar_sd: dict, lidar2ego: np.ndarray, ego2global: np.ndarray, where: str) -> tuple[Sweep, ...]:
        """The past sweeps of a keyframe, each with its own calibration and ego pose (module docstring)."""
        past = self._past_sweeps(lidar_sd)
        paths = [self.root / sd["filename"] for sd in past]
        check_sweep_files(paths, "nuscenes_bin", self.sweeps, where)
        return tuple(
            Sweep(str(path), int(sd["timestamp"]),
                  sweep_to_keyframe(lidar2ego, ego2global, self._pose(self._calib[sd["calibrated_sensor_token"]]),
                                    self._pose(self._ego[sd["ego_pose_token"]])))
            for sd, path in zip(past, paths)
        )

    def _camera(self, sds: dict, channel: str, lidar2global: np.ndarray, where: str) -> Camera:
        sd = sds.get(channel)
        if sd is None:
            raise DataError(f"sample has no {channel} keyframe", where=where,
                            fix="set dataset.cameras to the cameras every sample has")
        calib = self._calib[sd["calibrated_sensor_token"]]
        cam2ego = self._pose(calib)
        ego2global = self._pose(self._ego[sd["ego_pose_token"]])
        image = self.root / sd["filename"]
        if sd.get("width") and sd.get("height"):
            if not image.is_file():
                raise DataError("image not found", where=image,
                                fix="check dataset.root and that the camera images were copied")
            width, height = int(sd["width"]), int(sd["height"])
        else:
            width, height = read_image_size(image)
        K = np.asarray(calib.get("camera_intrinsic") or [], dtype=np.float64)
        if K.shape != (3, 3):
            raise DataError(f"camera_intrinsic of {channel} must be 3x3, got shape {K.shape}",
                            where=self.table_dir / "calibrated_sensor.json", fix="re-copy the calibration of this camera")
        lidar2cam = invert_pose(cam2ego) @ invert_pose(ego2global) @ lidar2global
        return Camera(channel, str(image), K, lidar2cam, width, height)

    def _gt(self, frame_id: str, lidar2global: np.ndarray) -> GTBoxes:
        anns = [a for a in self._sample_anns.get(frame_id, []) if self._class_of(a) is not None]
        if not anns:
            return GTBoxes.empty()
        where = self.table_dir / "sample_annotation.json"
        n = len(anns)
        try:
            centre = np.array([a["translation"] for a in anns], dtype=np.float64).reshape(n, 3)
            wlh = np.array([a["size"] for a in anns], dtype=np.float64).reshape(n, 3)
            rot = quaternion_to_matrix(np.array([a["rotation"] for a in anns], dtype=np.float64).reshape(n, 4))
        except ValueError as exc:
            raise DataError(f"malformed annotation translation/size/rotation: {exc}", where=where,
                            fix="each annotation needs translation (3), size (w, l, h) and rotation (w, x, y, z)") from None
        bad = ~np.all(np.isfinite(wlh) & (wlh > 0), axis=1) | ~np.all(np.isfinite(centre), axis=1)
        if bad.any():
            tokens = [anns[i]["token"] for i in np.flatnonzero(bad)[:3]]
            raise DataError(f"annotations {tokens} have non-positive or non-finite size/translation", where=where,
                            fix="fix or remove these annotations")
        global2lidar = invert_pose(lidar2global)
        boxes = np.empty((len(anns), 7))
        boxes[:, :3] = centre @ global2lidar[:3, :3].T + global2lidar[:3, 3]
        boxes[:, 3:6] = wlh[:, [1, 0, 2]]
        boxes[:, 6] = normalize_yaw(yaw_of(global2lidar[:3, :3] @ rot))
        vel_global = np.array([self._box_velocity(a) for a in anns])
        vel_global[:, 2] = 0.0
        velocity = (vel_global @ global2lidar[:3, :3].T)[:, :2]
        return GTBoxes(
            boxes=boxes,
            classes=np.array([self._class_of(a) for a in anns], dtype=object),
            num_points=np.array([int(a["num_lidar_pts"]) for a in anns], dtype=np.int64),
            ids=np.array([a["token"] for a in anns], dtype=object),
            velocity=velocity,
            attributes=np.array([self._attribute_of(a) for a in anns], dtype=object),
        )

    def _attribute_of(self, ann: dict) -> str:
        """The annotation's attribute name, '' without one (devkit ``load_gt``: more than one is an error)."""
        tokens = ann.get("attribute_tokens") or []
        if len(tokens) > 1:
            raise DataError(f"annotation {ann['token']} has {len(tokens)} attribute tokens, the devkit allows at most one",
                            where=self.table_dir / "sample_annotation.json", fix="keep one attribute per annotation")
        if not tokens:
            return ""
        if tokens[0] not in self._attribute_name:
            raise DataError(f"annotation {ann['token']} refers to attribute {tokens[0]!r}, which is not in "
                            f"{ATTRIBUTE_TABLE}.json", where=self.table_dir / f"{ATTRIBUTE_TABLE}.json",
                            fix="copy the attribute.json of this nuScenes version with the annotations")
        return str(self._attribute_name[tokens[0]])

    def _class_of(self, ann: dict) -> str | None:
        return self._category_class[self._instance_category[ann["instance_token"]]]

    def _box_velocity(self, ann: dict) -> np.ndarray:
        """Global-frame velocity (3,) in m/s of an annotation, ``NuScenes.box_velocity`` semantics."""
        has_prev, has_next = bool(ann["prev"]), bool(ann["next"])
        if not (has_prev or has_next):
            return np.full(3, np.nan)
        first = self._ann[ann["prev"]] if has_prev else ann
        last = self._ann[ann["next"]] if has_next else ann
        dt = 1e-6 * (self._samples[last["sample_token"]]["timestamp"] - self._samples[first["sample_token"]]["timestamp"])
        if dt <= 0:
            raise DataError(f"annotation {ann['token']}: prev/next samples are not in time order (dt = {dt:.6f} s)",
                            where=self.table_dir / "sample_annotation.json", fix="fix the prev/next links of this track")
        max_dt = MAX_VELOCITY_GAP_S * (2.0 if has_prev and has_next else 1.0)
        if dt > max_dt:
            return np.full(3, np.nan)
        if not all(np.all(np.isfinite(np.asarray(a["translation"], dtype=np.float64))) for a in (first, last)):
            # The broken annotation fails its own frame; here its neighbours' velocity is unknown.
            return np.full(3, np.nan)
        return (np.asarray(last["translation"], dtype=np.float64) - np.asarray(first["translation"], dtype=np.float64)) / dt


class NuScenesConfig(DatasetConfig):
    """``root``: the folder holding ``<version>/``, ``samples/`` and ``sweeps/``."""

    kind: Literal["nuscenes"] = "nuscenes"
    #: table folder under ``root``.
    version: str = "v1.0-mini"


ADAPTER = AdapterKind("nuscenes", NuScenesConfig,
                      lambda c: NuScenesAdapter(c.root, c.version, c.cameras, c.max_frames, sweeps=c.sweeps),
                      NUSCENES_CATEGORIES)
