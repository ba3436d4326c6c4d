"""Adapter for mmdetection3d v2 nuScenes info files (``*.pkl``, ``metainfo`` + ``data_list``).

Each ``data_list`` entry is one keyframe; the frame id is its sample ``token``. The entry already
holds everything in the lidar frame:

* ``lidar_points``: ``lidar_path``, ``lidar2ego`` (4x4), ``num_pts_feats``; ``ego2global`` (4x4).
* ``images[CAM]``: ``img_path``, ``cam2img`` (3x3 K), ``lidar2cam`` (4x4, camera-time ego pose folded in).
* ``instances``: ``bbox_3d = (x, y, z, l, w, h, yaw)`` in the lidar frame with **z at the box
  centre** (mmdetection3d's nuScenes converter stores the devkit's ``box.center``; its dataset
  builds ``LiDARInstance3DBoxes(..., origin=(0.5, 0.5, 0.5))``; the real demo frame confirms it:
  61/69 point counts match ``num_lidar_pts`` with centre z, 14/69 with bottom z),
  ``bbox_label_3d`` into ``metainfo.categories`` (-1 = not a detection class), ``num_lidar_pts``,
  ``velocity`` (vx, vy) in the lidar frame.
* ``cam_instances[CAM]``: projected 2D boxes ``bbox = (x1, y1, x2, y2)`` with ``bbox_label``.
* Attributes: mmdetection3d's converter puts ``attr_label`` (an index into
  :data:`MMDET3D_ATTRIBUTES`, the annotation's first attribute token) on the camera instances
  only; a GT box takes the ``attr_label`` of its own instance when the info has one there, else of
  the camera instances of its class whose ``bbox_3d`` centre is its centre through that camera's
  ``lidar2cam`` (within :data:`CAM_MATCH_M`), else '' (a box seen by no camera). An info without
  any ``attr_label`` gives '' everywhere and a warning, once per file.

Relative file names resolve against the .pkl's folder, then against ``samples/<channel>/``
under it (mmdetection3d's default data prefix).

Past sweeps (``dataset.sweeps = N > 1``): the first N - 1 of the entry's v2 ``lidar_sweeps``
(``lidar_points.lidar_path``, ``lidar_points.lidar2ego`` + ``ego2global`` or else
``lidar_points.lidar2sensor``, ``timestamp`` in seconds) or v1 ``sweeps`` (``data_path``,
``sensor2lidar_rotation`` / ``sensor2lidar_translation``, ``timestamp`` in microseconds), newest
first; a sweep file resolves under the .pkl's folder (:meth:`NuScenesInfoAdapter._sweep_file`).
An entry without such a list, or sweep files that are not there, is an error naming them (with
``dataset.sweeps = 1`` none is read). Accumulation: :mod:`labelfactory.data.sweeps`.

The .pkl is a Python pickle (mmdetection3d stores its infos so), and a plain ``pickle.load`` can
run code. It is read by :func:`labelfactory.data.safe_pickle.load_data_pickle`, which builds only
builtin containers/scalars and numpy arrays/scalars and refuses any other class with an error
naming it, before anything of the file is called; the parsed info is cached per process (by
path, size, mtime and inode). The driver reads it once per run: a task that reads the adapter
(ingest's, detect2d's with the ``dataset`` backend) carries the entries of its frames
(:meth:`NuScenesInfoAdapter.for_frames`), so no worker opens the file.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Literal

import numpy as np

from labelfactory.data.adapters import AdapterKind, DatasetConfig
from labelfactory.data.checks import check_lidar_file, check_unique, fingerprint_of, read_image_size, select_cameras
from labelfactory.data.nuscenes import NUSCENES_CAMERAS, NUSCENES_CATEGORIES
from labelfactory.data.safe_pickle import load_data_pickle
from labelfactory.data.frame import Camera, Frame, GTBoxes
from labelfactory.data.sweeps import Sweep, check_sweep_files, sweep_to_keyframe
from labelfactory.errors import DataError, UnknownClassError
from labelfactory.geometry.boxes import normalize_yaw

LIDAR_CHANNEL = "LIDAR_TOP"
#: mmdetection3d's ``nus_attributes``, indexed by ``attr_label``; 'None' is no attribute ('').
MMDET3D_ATTRIBUTES: tuple[str, ...] = (
    "cycle.with_rider", "cycle.without_rider", "pedestrian.moving", "pedestrian.standing",
    "pedestrian.sitting_lying_down", "vehicle.moving", "vehicle.parked", "vehicle.stopped", "None",
)
#: a camera instance is a GT box's when their centres agree this closely (metres, camera frame).
CAM_MATCH_M = 1e-3

log = logging.getLogger(__name__)
_WARNED_NO_ATTRIBUTES: set[Path] = set()


class NuScenesInfoAdapter:
    """Frames of one mmdetection3d v2 info file. See the module docstring for the format."""

    name = "nuscenes-info"

    def __init__(self, root: str | Path, info_file: str | Path = "", cameras: list[str] | tuple[str, ...] = (),
                 max_frames: int = 0, sweeps: int = 1):
        self.sweeps = int(sweeps)
        self._args = (root, info_file, list(cameras), max_frames, self.sweeps)
        self.root = Path(root).absolute()
        self.info_path = _find_info_file(self.root, str(info_file))
        self.base = self.info_path.parent
        entries, self._label_class = self._read()
        self._entries = {str(e["token"]): e for e in entries}
        where = self.info_path
        ids = check_unique([str(e["token"]) for e in entries], where)
        order = sorted(zip(entries, ids), key=lambda e: (self._scene_id(e[0]), float(e[0].get("timestamp", 0))))
        frames = [frame_id for _, frame_id in order]
        self._frames = frames[:max_frames] if max_frames else frames
        available = [c for c in NUSCENES_CAMERAS if any(c in e.get("images", {}) for e in entries)]
        available += sorted({c for e in entries for c in e.get("images", {})} - set(available))
        self.cameras = select_cameras(available, list(cameras), where)

    def __reduce__(self):
        """The full adapter pickles its arguments (unpickled, it reads the info file again); one of
        :meth:`for_frames` pickles its frames' parsed entries (plain data: nothing is read)."""
        if self._args is None:
            return (_restore, (type(self), self.__dict__))
        return (type(self), self._args)

    def for_frames(self, frame_ids: list[str]) -> "NuScenesInfoAdapter":
        """This adapter restricted to ``frame_ids`` (in that order), for a worker: it pickles as
        those frames' entries as parsed here, so the worker never opens the info file."""
        return _restore(type(self), {**self.__dict__, "_entries": {f: self._entry(f) for f in frame_ids},
                                     "_frames": list(frame_ids), "_args": None})

    def _read(self) -> tuple[list[dict], dict[int, str | None]]:
        info = load_data_pickle(self.info_path, "info file")
        if not isinstance(info, dict) or not isinstance(info.get("data_list"), list) or "metainfo" not in info:
            raise DataError("not an mmdetection3d v2 info file (needs 'metainfo' and 'data_list')", where=self.info_path,
                            fix="convert old infos with mmdetection3d tools/dataset_converters/update_infos_to_v2.py")
        if not all(isinstance(e, dict) and e.get("token") for e in info["data_list"]):
            raise DataError("every data_list entry must be a dict with a sample 'token'", where=self.info_path,
                            fix="re-create the info file with mmdetection3d >= 1.1")
        meta = info["metainfo"]
        categories = meta.get("categories")
        if categories is None and "classes" in meta:
            categories = {name: i for i, name in enumerate(meta["classes"])}
        if not isinstance(categories, dict):
            raise DataError("metainfo has no 'categories' map", where=self.info_path, fix="re-create the info file")
        label_class: dict[int, str | None] = {-1: None}
        for name, label in categories.items():
            try:
                label_class[int(label)] = NUSCENES_CATEGORIES.to_class(str(name))
            except UnknownClassError as exc:
                raise UnknownClassError(exc.message, where=f"{self.info_path} metainfo.categories", fix=exc.fix) from None
        return info["data_list"], label_class

    @staticmethod
    def _scene_id(entry: dict) -> str:
        """``scene_token`` when the entry has one, else the log name of the lidar file
        (``<log>__LIDAR_TOP__<timestamp>.pcd.bin``): v2 infos do not store the scene."""
        if entry.get("scene_token"):
            return str(entry["scene_token"])
        name = Path(str(entry.get("lidar_points", {}).get("lidar_path", ""))).name
        return name.split("__")[0] if "__" in name else ""

    # ---------------------------------------------------------------- protocol
    def list_frames(self) -> list[str]:
        return list(self._frames)

    def fingerprint(self, frame_id: str) -> str:
        entry = self._entry(frame_id)
        files = [self._resolve(entry.get("lidar_points", {}).get("lidar_path", ""), LIDAR_CHANNEL)]
        images = entry.get("images", {})
        files += [self._resolve(images[c].get("img_path", ""), c) for c in self.cameras if c in images]
        if self.sweeps > 1:
            with contextlib.suppress(DataError, KeyError, TypeError):  # load() reports a malformed sweep list
                files += [self._sweep_file(key, sw) for key, sw in self._sweep_entries(entry, "")]
        records = {"entry": entry, "cameras": self.cameras, "labels": sorted(self._label_class.items(), key=str)}
        return fingerprint_of(self.name, records, files)

    def load(self, frame_id: str) -> Frame:
        entry = self._entry(frame_id)
        where = f"{self.info_path} (token {frame_id})"
        try:
            lidar = entry["lidar_points"]
            if int(lidar.get("num_pts_feats", 5)) != 5:
                raise DataError(f"lidar has {lidar['num_pts_feats']} features per point, expected 5", where=where,
                                fix="use nuScenes .pcd.bin sweeps (x, y, z, intensity, ring)")
            lidar_path = self._resolve(lidar["lidar_path"], LIDAR_CHANNEL)
            check_lidar_file(lidar_path, "nuscenes_bin")
            cameras = tuple(self._camera(entry, name, where) for name in self.cameras)
            gt = self._gt(entry, frame_id, where)
            lidar2ego = _matrix(lidar["lidar2ego"], (4, 4), "lidar2ego", where)
            ego2global = _matrix(entry["ego2global"], (4, 4), "ego2global", where)
            sweeps = self._sweeps(entry, lidar2ego, ego2global, where)
        except KeyError as exc:
            raise DataError(f"info entry misses field {exc}", where=where,
                            fix="re-create the info file with mmdetection3d >= 1.1") from None
        timestamp = int(round(float(entry["timestamp"]) * 1e6))  # seconds -> microseconds
        return Frame(frame_id, self._scene_id(entry), timestamp, str(lidar_path), "nuscenes_bin", cameras, gt,
                     lidar2ego=lidar2ego, ego2global=ego2global, dataset=self.name, nsweeps=self.sweeps, sweeps=sweeps)

    def annotations_2d(self, frame_id: str) -> list[dict]:
        """The entry's ``cam_instances`` (projected GT boxes) of the selected cameras with a detection class."""
        entry = self._entry(frame_id)
        out = []
        for cam in self.cameras:
            for inst in entry.get("cam_instances", {}).get(cam, []):
                cls = self._class_of(inst.get("bbox_label", -1), f"{self.info_path} (token {frame_id})")
                if cls is None:
                    continue
                x1, y1, x2, y2 = (float(v) for v in inst["bbox"])
                out.append({"camera": cam, "x1": x1, "y1": y1, "x2": x2, "y2": y2, "class_name": cls})
        return out

    # ----------------------------------------------------------------- helpers
    def _entry(self, frame_id: str) -> dict:
        try:
            return self._entries[frame_id]
        except KeyError:
            raise DataError(f"unknown frame id {frame_id!r}", where=self.info_path,
                            fix="use an id from list_frames()") from None

    def _resolve(self, name: str, channel: str) -> Path:
        path = Path(str(name))
        if path.is_absolute():
            return path
        direct = self.base / path
        if direct.exists():
            return direct
        prefixed = self.base / "samples" / channel / path
        return prefixed if prefixed.exists() else direct

    def _sweep_entries(self, entry: dict, where: str) -> list[tuple[str, dict]]:
        """``(key, sweep)`` of the entry's first ``sweeps - 1`` past sweeps, newest first: v2
        ``lidar_sweeps`` or v1 ``sweeps`` (fewer when it lists fewer: the start of a scene, or an
        info made with a smaller ``max_sweeps``)."""
        if self.sweeps == 1:
            return []
        key = next((k for k in ("lidar_sweeps", "sweeps") if k in entry), None)
        if key is None or not isinstance(entry[key], list) or not all(isinstance(sw, dict) for sw in entry[key]):
            raise DataError(f"dataset.sweeps = {self.sweeps} needs the entry's past LiDAR sweeps, but it has no "
                            "'lidar_sweeps' (v2) or 'sweeps' (v1) list of dicts", where=where,
                            fix="set dataset.sweeps = 1, or re-create the info file with sweeps (mmdetection3d "
                                "create_data.py nuscenes --max-sweeps 10)")
        return [(key, sw) for sw in entry[key][: self.sweeps - 1]]

    def _sweep_file(self, key: str, sweep: dict) -> Path:
        """A sweep's point file under the info's folder: the path the info names, else its part from
        ``samples/`` or ``sweeps/`` on (v1 infos name ``./data/nuscenes/sweeps/...``), else
        ``sweeps/LIDAR_TOP/<name>`` or ``samples/LIDAR_TOP/<name>``; the first that exists (none: the
        second, or ``sweeps/LIDAR_TOP/<name>``, for the error)."""
        path = Path(str(sweep["lidar_points"]["lidar_path"] if key == "lidar_sweeps" else sweep["data_path"]))
        if path.is_absolute():
            return path
        tail = [i for i, part in enumerate(path.parts) if part in ("samples", "sweeps")]
        candidates = [self.base / path]
        if tail:
            candidates.append(self.base / Path(*path.parts[tail[-1]:]))
        candidates += [self.base / folder / LIDAR_CHANNEL / path.name for folder in ("sweeps", "samples")]
        return next((c for c in candidates if c.exists()), candidates[1])

    def _sweeps(self, entry: dict, lidar2ego: np.ndarray, ego2global: np.ndarray, where: str) -> tuple[Sweep, ...]:
        """The entry's past sweeps (module docstring); missing sweep files are one error naming them."""
        entries = self._sweep_entries(entry, where)
        paths = [self._sweep_file(key, sw) for key, sw in entries]
        check_sweep_files(paths, "nuscenes_bin", self.sweeps, where)
        return tuple(Sweep(str(path), *_sweep_pose(key, sw, lidar2ego, ego2global, f"{where} {key}[{i}]"))
                     for i, ((key, sw), path) in enumerate(zip(entries, paths)))

    def _class_of(self, label: object, where: str) -> str | None:
        try:
            return self._label_class[int(label)]
        except (KeyError, TypeError, ValueError):
            raise DataError(f"label {label!r} is not in metainfo.categories", where=where,
                            fix="re-create the info file (labels and categories disagree)") from None

    def _camera(self, entry: dict, name: str, where: str) -> Camera:
        img = entry.get("images", {}).get(name)
        if not img or not img.get("img_path"):
            raise DataError(f"entry has no image for camera {name}", where=where,
                            fix="set dataset.cameras to the cameras every entry has")
        image = self._resolve(img["img_path"], name)
        width, height = read_image_size(image)
        K = _matrix(img["cam2img"], None, f"{name} cam2img", where)[:3, :3]
        return Camera(name, str(image), K, _matrix(img["lidar2cam"], (4, 4), f"{name} lidar2cam", where), width, height)

    def _gt(self, entry: dict, frame_id: str, where: str) -> GTBoxes:
        keep = [(k, inst) for k, inst in enumerate(entry.get("instances", []))
                if self._class_of(inst.get("bbox_label_3d", -1), where) is not None]
        if not keep:
            return GTBoxes.empty()
        boxes = np.array([inst["bbox_3d"] for _, inst in keep], dtype=np.float64)
        if boxes.ndim != 2 or boxes.shape[1] < 7:
            raise DataError(f"bbox_3d must have 7 values, got shape {boxes.shape}", where=where,
                            fix="re-create the info file")
        boxes = boxes[:, :7].copy()
        bad = ~np.all(np.isfinite(boxes), axis=1) | ~np.all(boxes[:, 3:6] > 0, axis=1)
        if bad.any():
            raise DataError(f"instances {[keep[i][0] for i in np.flatnonzero(bad)[:5]]} have non-finite values or "
                            "non-positive sizes", where=where, fix="fix or remove these instances")
        boxes[:, 6] = normalize_yaw(boxes[:, 6])
        velocity = np.array([_velocity(inst.get("velocity")) for _, inst in keep])
        return GTBoxes(
            boxes=boxes,
            classes=np.array([self._label_class[int(inst["bbox_label_3d"])] for _, inst in keep], dtype=object),
            num_points=np.array([int(inst["num_lidar_pts"]) for _, inst in keep], dtype=np.int64),
            ids=np.array([f"{frame_id}:{k}" for k, _ in keep], dtype=object),
            velocity=velocity,
            attributes=self._attributes(entry, [inst for _, inst in keep], boxes[:, :3], where),
        )

    def _attributes(self, entry: dict, instances: list[dict], centres: np.ndarray, where: str) -> np.ndarray:
        """Attribute names (N,) of the kept ``instances`` (LiDAR ``centres`` (N, 3)); see the module docstring."""
        def name(label: object) -> str:
            try:
                attr = MMDET3D_ATTRIBUTES[int(label)]
            except (IndexError, TypeError, ValueError):
                raise DataError(f"attr_label {label!r} is not an index into mmdetection3d's nuScenes attributes "
                                f"{MMDET3D_ATTRIBUTES}", where=where, fix="re-create the info file") from None
            return "" if attr == "None" else attr

        found: list[set[str]] = [{name(inst["attr_label"])} if "attr_label" in inst else set() for inst in instances]
        labels = np.array([int(inst["bbox_label_3d"]) for inst in instances])
        any_label = any("attr_label" in inst for inst in instances)
        for cam, cam_insts in entry.get("cam_instances", {}).items():
            cam_insts = [c for c in cam_insts if "attr_label" in c and c.get("bbox_3d") is not None]
            if not cam_insts:
                continue
            any_label = True
            lidar2cam = _matrix(entry.get("images", {}).get(cam, {}).get("lidar2cam"), (4, 4), f"{cam} lidar2cam", where)
            in_cam = centres @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
            cam_centres = np.array([c["bbox_3d"][:3] for c in cam_insts], dtype=np.float64).reshape(-1, 3)
            same = (np.linalg.norm(in_cam[:, None] - cam_centres[None], axis=2) < CAM_MATCH_M) & (
                labels[:, None] == np.array([int(c.get("bbox_label_3d", -1)) for c in cam_insts])[None])
            for i, j in zip(*np.nonzero(same)):
                found[i].add(name(cam_insts[j]["attr_label"]))
        clash = [i for i, f in enumerate(found) if len(f) > 1]
        if clash:
            raise DataError(f"GT boxes {clash[:5]} get different attributes from their instances / camera instances "
                            f"({[sorted(found[i]) for i in clash[:5]]})", where=where, fix="re-create the info file")
        if not any_label and self.info_path not in _WARNED_NO_ATTRIBUTES:
            _WARNED_NO_ATTRIBUTES.add(self.info_path)
            log.warning("%s: no attr_label in instances or cam_instances: GT attributes are '' and the attribute "
                        "error (AAE) is not measured on this dataset", self.info_path)
        return np.array([next(iter(f)) if f else "" for f in found], dtype=object)


def _restore(cls: type, state: dict) -> NuScenesInfoAdapter:
    """An adapter of :meth:`NuScenesInfoAdapter.for_frames` from its pickled state."""
    adapter = cls.__new__(cls)
    adapter.__dict__.update(state)
    return adapter


def _find_info_file(root: Path, info_file: str) -> Path:
    """``info_file`` (absolute, relative to ``root``, or relative to the cwd) or the single ``*.pkl`` under ``root``."""
    if info_file:
        path = Path(info_file)
        for candidate in ([path] if path.is_absolute() else [root / path, path]):
            if candidate.is_file():
                return candidate.absolute()
        raise DataError("info file not found", where=root / path, fix="set dataset.info_file to an existing .pkl")
    pkls = sorted(root.glob("*.pkl")) if root.is_dir() else []
    if len(pkls) != 1:
        raise DataError(f"expected exactly one *.pkl info file, found {[p.name for p in pkls]}", where=root,
                        fix="set dataset.info_file to the info .pkl to read")
    return pkls[0]


def _sweep_pose(key: str, sweep: dict, lidar2ego: np.ndarray, ego2global: np.ndarray,
                where: str) -> tuple[int, np.ndarray]:
    """``(timestamp us, sweep2lidar (4, 4))`` of one past sweep of a keyframe with poses ``lidar2ego``
    / ``ego2global``: v2 through its own ``lidar_points.lidar2ego`` and ``ego2global`` (the inverse
    of ``lidar2sensor`` when it has not both), timestamp in seconds; v1 ``sensor2lidar_rotation`` /
    ``_translation`` (``p_lidar = R @ p + t``), timestamp in microseconds."""
    if key == "sweeps":
        T = np.eye(4)
        T[:3, :3] = _matrix(sweep["sensor2lidar_rotation"], (3, 3), "sensor2lidar_rotation", where)
        T[:3, 3] = _matrix(np.ravel(sweep["sensor2lidar_translation"])[None], (1, 3), "sensor2lidar_translation", where)[0]
        return int(sweep["timestamp"]), T
    points = sweep["lidar_points"]
    if points.get("lidar2ego") is not None and sweep.get("ego2global") is not None:
        T = sweep_to_keyframe(lidar2ego, ego2global, _matrix(points["lidar2ego"], (4, 4), "lidar2ego", where),
                              _matrix(sweep["ego2global"], (4, 4), "ego2global", where))
    else:
        T = np.linalg.inv(_matrix(points["lidar2sensor"], (4, 4), "lidar2sensor", where))
    return int(round(float(sweep["timestamp"]) * 1e6)), T


def _velocity(value: object) -> np.ndarray:
    """(vx, vy) of an instance; NaN when the info has none."""
    v = np.full(2, np.nan) if value is None else np.asarray(value, dtype=np.float64).reshape(-1)
    return v[:2] if v.size >= 2 else np.full(2, np.nan)


def _matrix(value: object, shape: tuple[int, int] | None, what: str, where: str) -> np.ndarray:
    """A finite float matrix of ``shape`` (or any square 3x3/4x4 when None)."""
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        m = np.zeros(0)
    ok = m.shape == shape if shape else m.ndim == 2 and m.shape[0] == m.shape[1] and m.shape[0] in (3, 4)
    if not ok or not np.all(np.isfinite(m)):
        raise DataError(f"{what} must be a finite {shape or '3x3/4x4'} matrix, got shape {m.shape}", where=where,
                        fix="re-create the info file")
    return m


class NuScenesInfoConfig(DatasetConfig):
    """``root``: the info file's folder."""

    kind: Literal["nuscenes-info"] = "nuscenes-info"
    #: the mmdetection3d .pkl (absolute, or relative to ``root``); default: the single
    #: ``*.pkl`` under ``root``.
    info_file: str = ""


def _build(c: NuScenesInfoConfig) -> NuScenesInfoAdapter:
    return NuScenesInfoAdapter(c.root, c.info_file, c.cameras, c.max_frames, sweeps=c.sweeps)


ADAPTER = AdapterKind("nuscenes-info", NuScenesInfoConfig, _build, NUSCENES_CATEGORIES,
                      pickled_index=lambda c: _find_info_file(Path(c.root).absolute(), c.info_file))
