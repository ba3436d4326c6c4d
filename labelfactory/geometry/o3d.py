"""Conversion between labelfactory boxes and Open3D oriented bounding boxes.

Open3D's ``OrientedBoundingBox(center, R, extent)`` spans ``extent[i]`` along column ``R[:, i]``.
A labelfactory box ``(x, y, z, l, w, h, yaw)`` maps to ``center = (x, y, z)``,
``R = rotation_z(yaw)`` and ``extent = (l, w, h)``. Open3D is imported lazily, so importing
:mod:`labelfactory.geometry` stays cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from labelfactory.errors import DataError
from labelfactory.geometry.boxes import normalize_yaw, rotation_z
from labelfactory.geometry.iou import validate_boxes

if TYPE_CHECKING:  # pragma: no cover
    import open3d


def to_o3d_obb(
    box: np.ndarray, color: tuple[float, float, float] | None = None
) -> "open3d.geometry.OrientedBoundingBox":
    """One box ``(7,)`` (x, y, z, l, w, h, yaw; metres, radians) -> ``open3d.geometry.OrientedBoundingBox``.

    ``color``: optional RGB in [0, 1] for drawing.
    """
    import open3d as o3d

    b = validate_boxes(box, "box")
    if b.shape[0] != 1:
        raise DataError(f"to_o3d_obb converts one box, got {b.shape[0]}", where="box",
                        fix="convert boxes one at a time: [to_o3d_obb(b) for b in boxes]")
    b = b[0]
    obb = o3d.geometry.OrientedBoundingBox(b[:3].copy(), rotation_z(b[6]), b[3:6].copy())
    if color is not None:
        obb.color = np.asarray(color, dtype=np.float64)
    return obb


def from_o3d_obb(obb: "open3d.geometry.OrientedBoundingBox", max_tilt: float = 1e-6) -> np.ndarray:
    """``open3d.geometry.OrientedBoundingBox`` -> box ``(7,)`` in the labelfactory convention.

    Any column order of ``obb.R`` is accepted (e.g. boxes from ``get_oriented_bounding_box``): the
    column closest to ±z becomes the height axis, the first of the other two the heading. Raises
    :class:`DataError` when that axis is tilted from z by more than ``max_tilt`` radians (an
    upright box cannot represent it); with a larger ``max_tilt`` the box is made upright, keeping
    its centre and extents.
    """
    R = np.asarray(obb.R, dtype=np.float64)
    extent = np.asarray(obb.extent, dtype=np.float64)
    up = int(np.argmax(np.abs(R[2])))
    tilt = float(np.arccos(np.clip(np.abs(R[2, up]), 0.0, 1.0)))
    if tilt > max_tilt:
        raise DataError(f"oriented box is tilted {np.degrees(tilt):.4f} deg from upright", where="obb",
                        fix="pass a larger max_tilt to make it upright, or fit an upright box (yaw only)")
    heading = [k for k in range(3) if k != up][0]
    across = 3 - up - heading
    yaw = normalize_yaw(np.arctan2(R[1, heading], R[0, heading]))
    centre = np.asarray(obb.center, dtype=np.float64)
    return np.array([*centre, extent[heading], extent[across], extent[up], float(yaw)])
