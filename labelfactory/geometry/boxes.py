"""The box convention, stated once.

Every 3D box in labelfactory is a row of 7 floats ``(x, y, z, l, w, h, yaw)``:

* frame: the LiDAR sensor frame of its frame (nuScenes LIDAR_TOP: x right-forward, z up;
  KITTI velodyne: x forward, y left, z up),
* ``x, y, z``: the box **centre** in metres (z is the centre, not the bottom face),
* ``l, w, h``: full extents in metres; ``l`` along the heading, ``w`` across it, ``h`` along +z,
* ``yaw``: heading in radians, rotation about +z measured from +x towards +y (counter-clockwise
  seen from above), normalised to ``[-pi, pi)``.

This is OpenPCDet's ``(x, y, z, dx, dy, dz, heading)``. Arrays of boxes are ``(N, 7)`` float
arrays; Parquet stores them as columns ``x, y, z, l, w, h, yaw`` whose field metadata carries
:data:`BOX_FIELD_DOC` (see ``labelfactory.schemas``). Dataset adapters convert into this
convention and nothing else.

Corner order of :func:`box_corners` (OpenPCDet ``boxes_to_corners_3d``)::

        7 -------- 4
       /|         /|
      6 -------- 5 .
      | |        | |
      . 3 -------- 0
      |/         |/
      2 -------- 1

0-3 are the bottom face, 4-7 the top face; 0, 1, 4, 5 are the front (+l/2) corners.
"""

from __future__ import annotations

import numpy as np

BOX_DIM = 7
BOX_COLUMNS: tuple[str, ...] = ("x", "y", "z", "l", "w", "h", "yaw")
BOX_FIELD_DOC: dict[str, str] = {
    "x": "box centre x in the lidar frame, metres",
    "y": "box centre y in the lidar frame, metres",
    "z": "box centre z (centre, not bottom) in the lidar frame, metres",
    "l": "length along the heading, metres",
    "w": "width across the heading, metres",
    "h": "height along +z, metres",
    "yaw": "heading about +z from +x towards +y, radians in [-pi, pi)",
}
#: One-line statement of the convention, stored in Parquet schema metadata.
BOX_CONVENTION = "lidar frame; (x, y, z, l, w, h, yaw); z at box centre; l along heading; yaw about +z from +x, radians"

# Unit-cube corner template in the order documented above, (8, 3).
_CORNER_TEMPLATE = np.array(
    [
        [0.5, -0.5, -0.5],
        [0.5, 0.5, -0.5],
        [-0.5, 0.5, -0.5],
        [-0.5, -0.5, -0.5],
        [0.5, -0.5, 0.5],
        [0.5, 0.5, 0.5],
        [-0.5, 0.5, 0.5],
        [-0.5, -0.5, 0.5],
    ]
)
# Edges (pairs of corner indices) for drawing wireframes.
BOX_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 0),
    (4, 5), (5, 6), (6, 7), (7, 4),
    (0, 4), (1, 5), (2, 6), (3, 7),
)


def as_boxes(boxes: np.ndarray, name: str = "boxes") -> np.ndarray:
    """Validate and return ``boxes`` as a float64 ``(N, 7)`` array (accepts a single ``(7,)``)."""
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == BOX_DIM:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] < BOX_DIM:
        raise ValueError(f"{name} must have shape (N, 7) [x, y, z, l, w, h, yaw], got {arr.shape}")
    return arr[:, :BOX_DIM]


def normalize_yaw(yaw: np.ndarray | float) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``."""
    return (np.asarray(yaw, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def rotation_z(yaw: np.ndarray) -> np.ndarray:
    """Rotation matrices about +z. ``yaw`` (N,) radians -> (N, 3, 3)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.zeros(yaw.shape + (3, 3))
    rot[..., 0, 0] = c
    rot[..., 0, 1] = -s
    rot[..., 1, 0] = s
    rot[..., 1, 1] = c
    rot[..., 2, 2] = 1.0
    return rot


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners of 3D boxes. ``boxes`` (N, 7) -> (N, 8, 3) in the order documented above."""
    b = as_boxes(boxes)
    local = _CORNER_TEMPLATE[None] * b[:, None, 3:6]
    return np.einsum("nij,nkj->nki", rotation_z(b[:, 6]), local) + b[:, None, :3]


def bev_corners(boxes: np.ndarray) -> np.ndarray:
    """BEV footprint corners, counter-clockwise. ``boxes`` (N, 7) -> (N, 4, 2)."""
    b = as_boxes(boxes)
    # bottom-face corners 0,1,2,3 are counter-clockwise seen from +z.
    return box_corners(b)[:, :4, :2]


def points_to_box_local(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Points expressed in each box's frame. ``points`` (P, >=3), ``boxes`` (N, 7) -> (N, P, 3)."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    b = as_boxes(boxes)
    d = pts[None, :, :] - b[:, None, :3]
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    return np.stack([lx, ly, d[..., 2]], axis=-1)


def points_in_boxes(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Membership mask. ``points`` (P, >=3), ``boxes`` (N, 7) -> bool (N, P).

    A point is inside when ``|local x| <= l/2 + margin``, ``|local y| <= w/2 + margin`` and
    ``|z - cz| <= h/2 + margin`` (closed faces). Processes boxes in chunks so memory stays
    bounded for large inputs.
    """
    pts = np.asarray(points, dtype=np.float64)
    b = as_boxes(boxes)
    out = np.zeros((b.shape[0], pts.shape[0]), dtype=bool)
    if b.shape[0] == 0 or pts.shape[0] == 0:
        return out
    chunk = max(1, int(4_000_000 // max(pts.shape[0], 1)))
    for start in range(0, b.shape[0], chunk):
        bb = b[start : start + chunk]
        local = points_to_box_local(pts, bb)
        half = bb[:, None, 3:6] / 2.0 + margin
        out[start : start + chunk] = np.all(np.abs(local) <= half, axis=-1)
    return out


def count_points_in_boxes(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Number of points inside each box (as :func:`points_in_boxes`), (N,) int64.

    Points are sorted by x once; each box only tests the points in its x-window (binary search),
    so the cost is O(P log P + sum of window sizes) rather than O(N * P).
    """
    pts = np.asarray(points, dtype=np.float64)
    b = as_boxes(boxes)
    counts = np.zeros(b.shape[0], dtype=np.int64)
    if b.shape[0] == 0 or pts.shape[0] == 0:
        return counts
    # Half-diagonal of the margin-grown footprint bounds |dx|, |dy| of every point inside it.
    radius = np.hypot(np.abs(b[:, 3] / 2.0 + margin), np.abs(b[:, 4] / 2.0 + margin))
    by_x = np.argsort(pts[:, 0], kind="stable")
    xs = pts[by_x, 0]
    lo = np.searchsorted(xs, b[:, 0] - radius, side="left")
    hi = np.searchsorted(xs, b[:, 0] + radius, side="right")
    for i in np.flatnonzero(hi > lo):
        cand = pts[by_x[lo[i] : hi[i]]]
        cand = cand[np.abs(cand[:, 1] - b[i, 1]) <= radius[i]]
        if cand.shape[0]:
            counts[i] = int(points_in_boxes(cand, b[i : i + 1], margin)[0].sum())
    return counts


def transform_points(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Apply a 4x4 homogeneous transform. ``points`` (P, >=3) -> (P, 3)."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    m = np.asarray(matrix, dtype=np.float64)
    return pts @ m[:3, :3].T + m[:3, 3]


def transform_boxes(boxes: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Move boxes by a rigid 4x4 transform whose rotation is about z only (e.g. lidar -> ego).

    Centres are transformed; yaw gains the rotation's heading. (N, 7) -> (N, 7).
    """
    b = as_boxes(boxes).copy()
    m = np.asarray(matrix, dtype=np.float64)
    b[:, :3] = transform_points(b[:, :3], m)
    b[:, 6] = normalize_yaw(b[:, 6] + np.arctan2(m[1, 0], m[0, 0]))
    return b
