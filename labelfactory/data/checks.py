"""Checks and fingerprints shared by the dataset adapters.

Camera selection, frame-id uniqueness, content fingerprints, a cheap LiDAR file-size check and a
header-only image-size reader. Every failure is a :class:`~labelfactory.errors.DataError` or
:class:`~labelfactory.errors.ConfigError` naming the file (or key) and the fix.

Fingerprints (``run.fingerprint``, set for a planning pass with :func:`fingerprint_mode`):

* ``"stat"`` (default): each sensor file's path, size and mtime. Fast (one ``stat`` per file),
  but an in-place edit that keeps the size and restores the mtime goes unnoticed.
* ``"content"``: also the sha256 of each file's bytes. Catches any edit, at the cost of reading
  every sensor file once per process; the digest is cached by path, size, mtime, ctime and inode
  (ctime changes on every write and cannot be set back, so an edit with the mtime restored is
  hashed again).
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
import os
import struct
from pathlib import Path
from typing import Iterable, Iterator, Literal

FingerprintMode = Literal["stat", "content"]
_MODE: contextvars.ContextVar[str] = contextvars.ContextVar("labelfactory_fingerprint_mode", default="stat")
_CONTENT: dict[tuple, str] = {}

import numpy as np

from labelfactory.data.lidar import lidar_format
from labelfactory.errors import ConfigError, DataError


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


@contextlib.contextmanager
def fingerprint_mode(mode: FingerprintMode) -> Iterator[None]:
    """Within the block, :func:`fingerprint_of` works in ``mode`` (see the module docstring)."""
    token = _MODE.set(mode)
    try:
        yield
    finally:
        _MODE.reset(token)


def fingerprint_of(name: str, records: object, files: Iterable[str | Path]) -> str:
    """sha256 hex over an adapter name, JSON-able ``records`` and each file's path, size and mtime
    (and, in ``"content"`` mode, the sha256 of its bytes).

    Missing files hash as size -1 (so :meth:`Adapter.load` reports them; fingerprinting never raises).
    """
    content = _MODE.get() == "content"
    h = hashlib.sha256(name.encode())
    h.update(json.dumps(records, sort_keys=True, default=_json_default).encode())
    for f in files:
        try:
            st = os.stat(f)
            ident = (str(f), st.st_size, st.st_mtime_ns)
            if content:
                ident += (content_digest(f, st),)
        except OSError:
            ident = (str(f), -1, -1)
        h.update(repr(ident).encode())
    return h.hexdigest()


def content_digest(path: str | Path, st: os.stat_result | None = None) -> str:
    """sha256 hex of the file's bytes, cached per process by path, size, mtime, ctime and inode."""
    st = st or os.stat(path)
    key = (str(path), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)
    if key not in _CONTENT:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        _CONTENT[key] = h.hexdigest()
    return _CONTENT[key]


def _json_default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON-able: {type(obj).__name__}")


def check_lidar_file(path: str | Path, fmt: str, fix: str = "re-copy the file from the original dataset") -> None:
    """Cheap pre-check of a LiDAR file (exists, non-empty, whole point records of format ``fmt``)
    without reading it; ``fix`` is the advice for a file of the wrong size."""
    try:
        size = os.stat(path).st_size
    except OSError:
        raise DataError("lidar file not found", where=path,
                        fix="check dataset.root and that the sweep was copied (or drop the frame)") from None
    record = lidar_format(fmt, where=path).record_bytes
    if size == 0 or size % record:
        raise DataError(f"lidar file has {size} bytes, not a positive multiple of {record} ({fmt}): "
                        "truncated or wrong format", where=path, fix=fix)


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

    from labelfactory.imageio import read_image

    img = read_image(path, cv2.IMREAD_UNCHANGED)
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
