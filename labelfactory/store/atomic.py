"""Atomic file writes: temp name in the same folder, fsync, rename, fsync the folder."""

from __future__ import annotations

import errno
import hashlib
import os
import re
import shutil
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


#: Names of the temp files and folders the store writes (``.<name>.tmp-<8 hex>``, and
#: ``.<name>.old-<8 hex>`` for a replaced artifact): the only names clean-up ever removes.
TEMP_PATTERN = re.compile(r"\..+\.(tmp|old)-[0-9a-f]{8}")


def temp_name(final: str | Path) -> Path:
    """A fresh temp path next to ``final`` (hidden from Parquet readers: it starts with ``.``)."""
    final = Path(final)
    return final.with_name(f".{final.name}.tmp-{uuid.uuid4().hex[:8]}")


def out_of_space(exc: BaseException) -> bool:
    """Is ``exc`` a full disk or an exhausted quota (``ENOSPC`` / ``EDQUOT``)?"""
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def free_bytes(path: str | Path) -> int:
    """Free bytes on the device of ``path`` (or of its nearest existing parent); 0 when unknown."""
    path = Path(path)
    while not path.exists() and path != path.parent:
        path = path.parent
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return 0


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(final: str | Path) -> Iterator[Path]:
    """Yield a temp path next to ``final``; on success fsync it and rename it into place.

    The temp name starts with ``.`` so pyarrow dataset discovery never reads it. On error the
    temp file is removed and ``final`` is untouched.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(final)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        fsync_dir(final.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes_atomic(final: str | Path, data: bytes) -> None:
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            block = fh.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()
