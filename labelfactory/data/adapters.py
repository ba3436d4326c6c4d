"""Dataset configuration, the adapter protocol and the adapter factory.

An adapter turns one dataset layout into :class:`~labelfactory.data.frame.Frame` objects in the
box convention of :mod:`labelfactory.geometry.boxes`. Adapters are cheap to construct (tables
and index files only; sensor files are touched lazily) and picklable, so every dask worker can
build its own from the :class:`DatasetConfig`.

Shared helpers for the adapters live here too: content fingerprints, sensor-file checks and a
header-only image-size reader.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import struct
from pathlib import Path
from typing import Iterable, Literal, Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labelfactory.data.frame import POINT_FORMATS, Frame
from labelfactory.errors import ConfigError, DataError

#: nuScenes camera channels in the devkit's order.
NUSCENES_CAMERAS: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)


class DatasetConfig(BaseModel):
    """Which dataset to read and how much of it."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["nuscenes", "nuscenes-info", "kitti", "synthetic"] = "synthetic"
    #: dataset root (nuscenes: the folder holding ``<version>/``, ``samples/``, ``sweeps/``;
    #: kitti: the folder holding ``training/`` or ``velodyne/``; nuscenes-info: the .pkl's folder).
    root: str = "data/synthetic"
    #: nuScenes table folder under ``root``.
    version: str = "v1.0-mini"
    #: nuscenes-info: the mmdetection3d .pkl (absolute, or relative to ``root``); default: the
    #: single ``*.pkl`` under ``root``.
    info_file: str = ""
    #: camera names to keep, in this order; empty = all cameras of the dataset.
    cameras: list[str] = []
    #: keep only the first ``max_frames`` frames (in list order); 0 = all.
    max_frames: int = Field(default=0, ge=0)
    #: kind="synthetic": keyword arguments of ``labelfactory.data.synthetic.generate``.
    synth: dict = {}


@runtime_checkable
class Adapter(Protocol):
    """What the runtime needs from a dataset."""

    name: str

    def list_frames(self) -> list[str]:
        """Frame ids in a deterministic order (scene, then timestamp)."""
        ...

    def fingerprint(self, frame_id: str) -> str:
        """sha256 hex of everything :meth:`load` reads for the frame (records + file stats)."""
        ...

    def load(self, frame_id: str) -> Frame:
        """The frame; raises :class:`~labelfactory.errors.DataError` naming the file and the fix."""
        ...

    def annotations_2d(self, frame_id: str) -> list[dict]:
        """Dataset-provided 2D boxes: dicts with ``camera, x1, y1, x2, y2`` (pixels), ``class_name``."""
        ...


def make_adapter(cfg: DatasetConfig) -> Adapter:
    """Build the adapter ``cfg.kind`` names. kind="synthetic" generates the data under
    ``cfg.root`` first when no ``v1.0-*`` table folder is there yet."""
    if cfg.kind == "nuscenes":
        from labelfactory.data.nuscenes import NuScenesAdapter

        return NuScenesAdapter(cfg.root, cfg.version, cfg.cameras, cfg.max_frames)
    if cfg.kind == "nuscenes-info":
        from labelfactory.data.nuscenes_info import NuScenesInfoAdapter

        return NuScenesInfoAdapter(cfg.root, cfg.info_file, cfg.cameras, cfg.max_frames)
    if cfg.kind == "kitti":
        from labelfactory.data.kitti import KittiAdapter

        return KittiAdapter(cfg.root, cfg.cameras, cfg.max_frames)
    if cfg.kind == "synthetic":
        from labelfactory.data.nuscenes import NuScenesAdapter

        root = Path(cfg.root)
        if not _table_versions(root):
            _generate_synthetic(root, cfg.synth)
        _check_synth_params(root, cfg.synth)
        return NuScenesAdapter(root, _pick_version(root, cfg.version), cfg.cameras, cfg.max_frames, name="synthetic")
    raise ConfigError(f"unknown dataset kind {cfg.kind!r}", where="dataset.kind",
                      fix="use nuscenes, nuscenes-info, kitti or synthetic")


def _table_versions(root: Path) -> list[str]:
    return sorted(p.name for p in root.glob("v1.0-*") if p.is_dir()) if root.is_dir() else []


def _pick_version(root: Path, wanted: str) -> str:
    versions = _table_versions(root)
    for choice in (wanted, "v1.0-synthetic"):
        if choice in versions:
            return choice
    if len(versions) == 1:
        return versions[0]
    raise DataError(f"cannot choose a table folder among {versions}", where=root,
                    fix="set dataset.version to one of them")


SYNTH_PARAMS_FILE = "synth.json"


def _check_synth_params(root: Path, synth: dict) -> None:
    """A generated dataset records its generator arguments; reusing it with others is an error,
    never a silent mix of an old dataset with a new config."""
    path = root / SYNTH_PARAMS_FILE
    if not synth or not path.exists():  # no arguments asked for, or a dataset made by `labelfactory synth`
        return
    recorded = json.loads(path.read_text())
    if recorded != json.loads(json.dumps(synth)):
        raise ConfigError(f"this synthetic dataset was generated with {recorded}, the config asks for {synth}",
                          where=root, fix="delete the folder to regenerate it, or point dataset.root elsewhere")


def _generate_synthetic(root: Path, synth: dict) -> None:
    """Generate into a private temp folder, then rename it into place, so concurrent callers
    never see (or write into) a half-written dataset."""
    if root.is_dir() and any(root.iterdir()):
        raise DataError("folder has files but no v1.0-* table folder", where=root,
                        fix="point dataset.root at an empty or missing folder to generate the synthetic dataset there")
    from labelfactory.data.synthetic import generate

    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        generate(tmp, **synth)
        (tmp / SYNTH_PARAMS_FILE).write_text(json.dumps(synth, sort_keys=True))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        if root.is_dir():
            root.rmdir()  # empty (checked above); fails if another process filled it meanwhile
        os.rename(tmp, root)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)  # another process finished first
        if not _table_versions(root):
            raise DataError("synthetic dataset could not be written", where=root,
                            fix="point dataset.root at an empty or missing folder") from None


def select_cameras(available: Iterable[str], wanted: list[str], where: str | Path) -> list[str]:
    """Camera names to load: ``wanted`` (checked against ``available``) or all ``available``."""
    available = list(available)
    if not wanted:
        return available
    missing = [c for c in wanted if c not in available]
    if missing:
        raise ConfigError(f"cameras {missing} not in the dataset (has {available})", where=f"dataset.cameras ({where})",
                          fix="list cameras the dataset has, or leave dataset.cameras empty for all")
    return list(wanted)


def check_unique(frame_ids: list[str], where: str | Path) -> list[str]:
    """Raise on an empty dataset or duplicated frame ids; returns ``frame_ids``."""
    if not frame_ids:
        raise DataError("dataset has no frames", where=where, fix="check dataset.root / dataset.version")
    if len(set(frame_ids)) != len(frame_ids):
        seen: set[str] = set()
        dup = sorted({f for f in frame_ids if f in seen or seen.add(f)})
        raise DataError(f"duplicated frame ids {dup[:5]}", where=where,
                        fix="remove the duplicated records (each frame must appear once)")
    return frame_ids


def fingerprint_of(name: str, records: object, files: Iterable[str | Path]) -> str:
    """sha256 hex over an adapter name, JSON-able ``records`` and each file's path, size and mtime.

    Missing files hash as size -1 (so :meth:`Adapter.load` reports them; fingerprinting never raises).
    """
    h = hashlib.sha256(name.encode())
    h.update(json.dumps(records, sort_keys=True, default=_json_default).encode())
    for f in files:
        try:
            st = os.stat(f)
            ident = (str(f), st.st_size, st.st_mtime_ns)
        except OSError:
            ident = (str(f), -1, -1)
        h.update(repr(ident).encode())
    return h.hexdigest()


def _json_default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON-able: {type(obj).__name__}")


def check_lidar_file(path: str | Path, fmt: str) -> None:
    """Cheap pre-check of a LiDAR file (exists, non-empty, whole point records) without reading it."""
    try:
        size = os.stat(path).st_size
    except OSError:
        raise DataError("lidar file not found", where=path,
                        fix="check dataset.root and that the sweep was copied (or drop the frame)") from None
    record = 4 * POINT_FORMATS[fmt]
    if size == 0 or size % record:
        raise DataError(f"lidar file has {size} bytes, not a positive multiple of {record} ({fmt}): "
                        "truncated or wrong format", where=path, fix="re-copy the file from the original dataset")


def read_image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of a PNG or JPEG from its header (no decoding); other formats via OpenCV."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(26)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                w, h = struct.unpack(">II", head[16:24])
                return int(w), int(h)
            if head[:2] == b"\xff\xd8":
                fh.seek(2)
                size = _jpeg_size(fh)
                if size is not None:
                    return size
    except FileNotFoundError:
        raise DataError("image not found", where=path,
                        fix="check dataset.root and that the camera images were copied") from None
    except OSError as exc:
        raise DataError(f"image unreadable: {exc}", where=path, fix="check permissions / re-copy the file") from None
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError("image cannot be decoded", where=path, fix="re-copy the file (it is corrupt or not an image)")
    return int(img.shape[1]), int(img.shape[0])


def _jpeg_size(fh) -> tuple[int, int] | None:
    """Walk JPEG markers up to the first start-of-frame; None when the stream is malformed."""
    while True:
        marker = fh.read(2)
        if len(marker) < 2 or marker[0] != 0xFF:
            return None
        code = marker[1]
        if code in (0xD8, 0x01) or 0xD0 <= code <= 0xD7:  # markers without a length
            continue
        seg = fh.read(2)
        if len(seg) < 2:
            return None
        length = struct.unpack(">H", seg)[0]
        if 0xC0 <= code <= 0xCF and code not in (0xC4, 0xC8, 0xCC):
            data = fh.read(5)
            if len(data) < 5:
                return None
            h, w = struct.unpack(">HH", data[1:5])
            return int(w), int(h)
        fh.seek(length - 2, os.SEEK_CUR)
