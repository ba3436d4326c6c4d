"""Image files in and out through bytes: the one place the tree reads or writes an image with OpenCV.

``cv2.imread`` / ``cv2.imwrite`` take a path string and hand it to C++; a file name that is not
valid UTF-8 (a surrogate-escaped ``str`` on Linux) crashes the process inside OpenCV. Here Python
opens the file (any name the OS accepts) and OpenCV only decodes or encodes bytes
(``cv2.imdecode`` / ``cv2.imencode``), which gives the same pixels and the same file bytes as
``imread`` / ``imwrite``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def read_image(path: str | Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray | None:
    """The decoded image (OpenCV layout: BGR, ``(H, W[, C])``, ``flags`` as for ``cv2.imread``),
    or None when the file is missing, unreadable, empty or not an image (as ``cv2.imread``)."""
    try:
        data = np.fromfile(Path(path), dtype=np.uint8)
    except (OSError, ValueError):
        return None
    if data.size == 0:
        return None
    return cv2.imdecode(data, flags)


def write_image(path: str | Path, image: np.ndarray, params: list[int] | tuple[int, ...] = ()) -> bool:
    """Encode ``image`` in the format of ``path``'s suffix (e.g. ``.png``, ``.jpg``) and write it;
    False when the suffix is not an image format, encoding fails or the file cannot be written
    (as ``cv2.imwrite``)."""
    path = Path(path)
    try:
        ok, data = cv2.imencode(path.suffix, image, list(params))
    except cv2.error:
        return False
    if not ok:
        return False
    try:
        path.write_bytes(data.tobytes())
    except OSError:
        return False
    return True
