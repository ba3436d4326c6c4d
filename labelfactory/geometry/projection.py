"""Projection of LiDAR-frame points and boxes into camera images.

Cameras are described by a 3x3 intrinsic matrix ``K`` and a 4x4 ``lidar2cam`` extrinsic
(``p_cam = lidar2cam @ p_lidar``); the camera frame is OpenCV's (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np

from labelfactory.geometry.boxes import box_corners, transform_points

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


def _clip_segment_near(a: np.ndarray, b: np.ndarray, min_depth: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Clip a camera-frame segment to ``z >= min_depth``; None when fully behind."""
    za, zb = a[2], b[2]
    if za < min_depth and zb < min_depth:
        return None
    if za >= min_depth and zb >= min_depth:
        return a, b
    t = (min_depth - za) / (zb - za)
    p = a + t * (b - a)
    return (p, b) if za < min_depth else (a, p)


def box_to_image_rect(
    boxes: np.ndarray,
    K: np.ndarray,
    lidar2cam: np.ndarray,
    width: int,
    height: int,
    min_depth: float = MIN_DEPTH,
) -> tuple[np.ndarray, np.ndarray]:
    """Image-clipped enclosing 2D rectangle of projected 3D boxes.

    Edges crossing the near plane are clipped at ``z = min_depth`` before projection, so boxes
    partly behind the camera give the rectangle of their visible part. Returns ``rects`` (N, 4)
    ``(x1, y1, x2, y2)`` pixels clipped to the image and ``valid`` (N,) bool: False when the box is
    entirely behind the camera or its rectangle has zero area inside the image.
    """
    from labelfactory.geometry.boxes import BOX_EDGES

    corners = box_corners(boxes)  # (N, 8, 3)
    n = corners.shape[0]
    rects = np.zeros((n, 4))
    valid = np.zeros(n, dtype=bool)
    if n == 0:
        return rects, valid
    cam = transform_points(corners.reshape(-1, 3), lidar2cam).reshape(n, 8, 3)
    K = np.asarray(K, dtype=np.float64)
    all_front = np.all(cam[:, :, 2] >= min_depth, axis=1)
    # Fast path: boxes fully in front project their 8 corners directly.
    if all_front.any():
        c = cam[all_front]
        uvw = c @ K.T
        uv = uvw[..., :2] / uvw[..., 2:3]
        rects[all_front] = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
        valid[all_front] = True
    for i in np.flatnonzero(~all_front):
        pts = [cam[i, k] for k in range(8) if cam[i, k, 2] >= min_depth]
        for a, b in BOX_EDGES:
            seg = _clip_segment_near(cam[i, a], cam[i, b], min_depth)
            if seg is not None:
                pts.extend(seg)
        if not pts:
            continue
        p = np.asarray(pts) @ K.T
        uv = p[:, :2] / p[:, 2:3]
        rects[i] = [*uv.min(axis=0), *uv.max(axis=0)]
        valid[i] = True
    rects[:, [0, 2]] = np.clip(rects[:, [0, 2]], 0, width)
    rects[:, [1, 3]] = np.clip(rects[:, [1, 3]], 0, height)
    valid &= (rects[:, 2] > rects[:, 0]) & (rects[:, 3] > rects[:, 1])
    return rects, valid
