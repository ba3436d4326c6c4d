"""Projection of LiDAR-frame points and boxes into camera images.

Cameras are described by a 3x3 intrinsic matrix ``K`` and a 4x4 ``lidar2cam`` extrinsic
(``p_cam = lidar2cam @ p_lidar``); the camera frame is OpenCV's (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np

from labelfactory.errors import ConfigError
from labelfactory.geometry.boxes import box_corners, transform_points
from labelfactory.geometry.iou import clip_polygons

MIN_DEPTH = 0.1  # metres; points closer than this to the image plane count as behind it


def project_points(points: np.ndarray, K: np.ndarray, lidar2cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project lidar points to pixels. ``points`` (P, >=3) -> ``uv`` (P, 2), ``depth`` (P,).

    ``depth`` is the camera-frame z in metres; ``uv`` is only meaningful where
    ``depth > MIN_DEPTH`` (see :func:`in_front`).
    """
    cam = transform_points(points, lidar2cam)
    depth = cam[:, 2]
    safe = np.where(np.abs(depth) < 1e-9, 1e-9, depth)
    uvw = cam @ np.asarray(K, dtype=np.float64).T
    uv = uvw[:, :2] / safe[:, None]
    return uv, depth


def in_front(depth: np.ndarray, min_depth: float = MIN_DEPTH) -> np.ndarray:
    """Mask of points in front of the camera."""
    return np.asarray(depth) > min_depth


def in_image(uv: np.ndarray, depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Mask of projected points that land inside a ``width`` x ``height`` image and in front."""
    return in_front(depth) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)


def unproject(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, lidar2cam: np.ndarray) -> np.ndarray:
    """Pixels with camera-frame depth back to lidar-frame points. (P, 2), (P,) -> (P, 3)."""
    uv = np.asarray(uv, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float64)
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    rays = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1) @ Kinv.T
    cam = rays * depth[:, None]
    cam2lidar = np.linalg.inv(np.asarray(lidar2cam, dtype=np.float64))
    return transform_points(cam, cam2lidar)


# The six faces of a box as corner indices (order of ``box_corners``), each a boundary loop.
_BOX_FACES = np.array(
    [
        [0, 1, 2, 3],  # bottom
        [4, 5, 6, 7],  # top
        [0, 1, 5, 4],  # front (+l/2)
        [2, 3, 7, 6],  # back
        [1, 2, 6, 5],  # left (+w/2)
        [3, 0, 4, 7],  # right
    ]
)


def box_to_image_rect(
    boxes: np.ndarray,
    K: np.ndarray,
    lidar2cam: np.ndarray,
    width: int,
    height: int,
    min_depth: float = MIN_DEPTH,
) -> tuple[np.ndarray, np.ndarray]:
    """Image-clipped enclosing 2D rectangle of projected 3D boxes.

    The rectangle is the bounding box of the part of the box's silhouette that falls inside the
    image (nuScenes devkit ``post_process_coords`` semantics), computed exactly: each face is
    clipped to the near plane ``z >= min_depth`` in the camera frame, projected, and clipped to the
    image ``[0, width] x [0, height]`` (Sutherland–Hodgman, vectorised over boxes and faces).
    Boxes partly behind the camera therefore give the rectangle of their visible part. ``boxes``
    (N, 7) lidar frame. Returns ``rects`` (N, 4) ``(x1, y1, x2, y2)`` pixels and ``valid`` (N,)
    bool: False (with a zero rect) when the box is entirely behind the camera or its silhouette has
    zero area inside the image.
    """
    if not min_depth > 0:
        raise ConfigError(f"min_depth must be > 0 metres, got {min_depth!r}", where="min_depth",
                          fix="use a small positive near-plane distance such as MIN_DEPTH = 0.1")
    corners = box_corners(boxes)  # (N, 8, 3)
    n = corners.shape[0]
    rects = np.zeros((n, 4))
    valid = np.zeros(n, dtype=bool)
    if n == 0:
        return rects, valid
    cam = transform_points(corners.reshape(-1, 3), lidar2cam).reshape(n, 8, 3)
    faces = cam[:, _BOX_FACES].reshape(n * 6, 4, 3)
    count = np.full(n * 6, 4)
    faces, count = clip_polygons(faces, count, axis=2, limit=-min_depth, sign=-1.0)  # z >= min_depth
    slot_valid = np.arange(faces.shape[1]) < count[:, None]
    uvw = faces @ np.asarray(K, dtype=np.float64).T
    w = np.where(slot_valid, uvw[..., 2], 1.0)
    uv = np.where(slot_valid[..., None], uvw[..., :2] / w[..., None], 0.0)
    for axis, limit, sign in ((0, width, 1.0), (0, 0.0, -1.0), (1, height, 1.0), (1, 0.0, -1.0)):
        uv, count = clip_polygons(uv, count, axis, limit, sign)
    slots = 6 * uv.shape[1]
    slot_valid = (np.arange(uv.shape[1]) < count[:, None]).reshape(n, slots)
    uv = uv.reshape(n, slots, 2)
    seen = slot_valid.any(axis=1)
    if seen.any():
        lo = np.where(slot_valid[seen, :, None], uv[seen], np.inf).min(axis=1)
        hi = np.where(slot_valid[seen, :, None], uv[seen], -np.inf).max(axis=1)
        rects[seen] = np.concatenate([lo, hi], axis=1)
    valid = seen & (rects[:, 2] > rects[:, 0]) & (rects[:, 3] > rects[:, 1])
    rects[~valid] = 0.0
    return rects, valid
