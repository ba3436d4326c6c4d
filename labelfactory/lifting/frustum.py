"""Camera-frustum geometry shared by every lifting method.

Conventions: lidar-frame points ``(P, 3)`` in metres; pixels ``(u, v)`` of the camera's image;
``depth`` is the camera-frame z (OpenCV camera: x right, y down, z forward), not the range. A 2D
box ``rect`` is ``(x1, y1, x2, y2)`` pixels. A point is *in* a rect when ``x1 <= u < x2`` and
``y1 <= v < y2`` (half-open, as in Find n' Propagate).

All transforms here are written element-wise (no BLAS), so the same point gives bit-identical
results whether it is transformed alone or in a batch. The FnP reference loop relies on this to
match the vectorised search exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labelfactory.data.frame import Camera

#: FnP clamps the camera depth to this before the perspective division (``project_to_camera``).
FNP_DEPTH_EPS = 1e-5


# Corner order of labelfactory.geometry.boxes.box_corners (0-3 bottom, 4-7 top, 0/1/4/5 front).
_BOX_CORNER_SIGNS = np.array(
    [[1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1]],
    dtype=np.float64,
) / 2.0


def box_corners_elementwise(boxes: np.ndarray) -> np.ndarray:
    """Corners of boxes ``(..., 7)`` -> ``(..., 8, 3)`` in the order of
    :func:`labelfactory.geometry.boxes.box_corners`, computed element-wise so a box gives
    bit-identical corners alone or in a batch."""
    local = boxes[..., None, 3:6] * _BOX_CORNER_SIGNS
    c = np.cos(boxes[..., 6])[..., None]
    s = np.sin(boxes[..., 6])[..., None]
    x = local[..., 0] * c - local[..., 1] * s + boxes[..., None, 0]
    y = local[..., 0] * s + local[..., 1] * c + boxes[..., None, 1]
    z = local[..., 2] + boxes[..., None, 2]
    return np.stack([x, y, z], axis=-1)


def rigid_transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``matrix[:3, :3] @ p + matrix[:3, 3]`` for points ``(..., 3)`` -> ``(..., 3)``, element-wise."""
    p = np.asarray(points, dtype=np.float64)
    m = np.asarray(matrix, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return np.stack(
        [m[i, 0] * x + m[i, 1] * y + m[i, 2] * z + m[i, 3] for i in range(3)],
        axis=-1,
    )


def cam_to_pixels(cam_xyz: np.ndarray, K: np.ndarray,
                  depth_eps: float = FNP_DEPTH_EPS) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``(..., 3)`` -> pixels ``(..., 2)`` and depth ``(...,)``.

    ``K`` is a pinhole matrix whose last row is ``(0, 0, 1)``.
    The depth is clamped to ``>= depth_eps`` before dividing (FnP's convention), so points behind
    the camera land far outside any image instead of mirroring into it.
    """
    x, y, z = cam_xyz[..., 0], cam_xyz[..., 1], cam_xyz[..., 2]
    depth = np.maximum(z, depth_eps)
    u = (K[0, 0] * x + K[0, 1] * y + K[0, 2] * z) / depth
    v = (K[1, 0] * x + K[1, 1] * y + K[1, 2] * z) / depth
    return np.stack([u, v], axis=-1), depth


def lidar_to_pixels(points: np.ndarray, camera: Camera,
                    depth_eps: float = FNP_DEPTH_EPS) -> tuple[np.ndarray, np.ndarray]:
    """Lidar points ``(..., 3)`` -> pixels ``(..., 2)``, clamped camera depth ``(...,)``."""
    return cam_to_pixels(rigid_transform(points, camera.lidar2cam), camera.K, depth_eps)


def pixels_to_lidar(uv: np.ndarray, depth: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels ``(..., 2)`` at camera depth ``(...,)`` back to lidar points ``(..., 3)``."""
    return _pixels_to_lidar(uv, depth, pixel_to_lidar_matrix(camera))


def pixel_to_lidar_matrix(camera: Camera) -> np.ndarray:
    """(4, 4) matrix mapping ``(u * d, v * d, d, 1)`` to the lidar frame: ``cam2lidar @ K^-1``."""
    kinv = np.eye(4)
    kinv[:3, :3] = np.linalg.inv(camera.K)
    return cam_to_lidar(camera) @ kinv


def _pixels_to_lidar(uv: np.ndarray, depth: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float64)
    pix = np.stack([uv[..., 0] * depth, uv[..., 1] * depth, depth], axis=-1)
    return rigid_transform(pix, matrix)


def cam_to_lidar(camera: Camera) -> np.ndarray:
    """The (4, 4) camera -> lidar transform (inverse of the rigid ``lidar2cam``)."""
    T = camera.lidar2cam
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def camera_centre(camera: Camera) -> np.ndarray:
    """Optical centre of the camera in the lidar frame, (3,)."""
    return cam_to_lidar(camera)[:3, 3]


def pixel_rays(uv: np.ndarray, camera: Camera) -> np.ndarray:
    """Lidar-frame directions ``(..., 3)`` of the rays through pixels ``(..., 2)``, scaled so the
    camera depth grows by 1 per unit (a point at depth d is ``camera_centre + d * ray``)."""
    return pixels_to_lidar(uv, np.ones(np.shape(uv)[:-1]), camera) - camera_centre(camera)


@dataclass(frozen=True)
class CameraView:
    """The frame's points that project into one camera image.

    ``index`` (Q,) int: rows of the frame's point array; ``uv`` (Q, 2) pixels; ``depth`` (Q,)
    camera depth in metres (> ``min_depth``); ``xyz`` (Q, 3) the lidar coordinates.
    """

    camera: Camera
    index: np.ndarray
    uv: np.ndarray
    depth: np.ndarray
    xyz: np.ndarray
    pix2lidar: np.ndarray  # (4, 4), see pixel_to_lidar_matrix

    def in_rect(self, rect: np.ndarray) -> np.ndarray:
        """Bool (Q,) mask of the points whose pixel is inside ``rect`` (half-open)."""
        x1, y1, x2, y2 = (float(v) for v in rect[:4])
        u, v = self.uv[:, 0], self.uv[:, 1]
        return (u >= x1) & (u < x2) & (v >= y1) & (v < y2)


def camera_view(points: np.ndarray, camera: Camera, min_depth: float = FNP_DEPTH_EPS,
                columns: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> CameraView:
    """Project the frame ``points`` (P, >=3) into ``camera``; keep in-image points deeper than
    ``min_depth`` (FnP keeps every point whose clamped projection is in the image).

    ``columns``: the frame's x, y, z as contiguous (P,) arrays (:func:`point_columns`), when
    several cameras project the same sweep (saves strided passes over it)."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    px, py, pz = columns if columns is not None else point_columns(xyz)
    m = camera.lidar2cam
    z = m[2, 0] * px + m[2, 1] * py + m[2, 2] * pz + m[2, 3]
    index = np.flatnonzero(z > min_depth)  # cheap pre-filter: only points in front are projected
    # lidar_to_pixels on the front points, written on the columns (same expressions: same bits).
    x, y, cz = px[index], py[index], pz[index]
    cx = m[0, 0] * x + m[0, 1] * y + m[0, 2] * cz + m[0, 3]
    cy = m[1, 0] * x + m[1, 1] * y + m[1, 2] * cz + m[1, 3]
    cz = z[index]
    K = camera.K
    depth = np.maximum(cz, FNP_DEPTH_EPS)
    u = (K[0, 0] * cx + K[0, 1] * cy + K[0, 2] * cz) / depth
    v = (K[1, 0] * cx + K[1, 1] * cy + K[1, 2] * cz) / depth
    keep = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    index = index[keep]
    uv = np.stack([u[keep], v[keep]], axis=-1)
    return CameraView(camera, index, uv, depth[keep], xyz[index], pixel_to_lidar_matrix(camera))


def point_columns(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z of points (P, >=3) as three contiguous float64 (P,) arrays."""
    pts = np.asarray(points, dtype=np.float64)
    return tuple(np.ascontiguousarray(pts[:, a]) for a in range(3))


# Corner template of FnP's ``get_cam_frustum`` in (u, v, depth) half-extent units.
_FRUSTUM_TEMPLATE = np.array(
    [
        [1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
        [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1],
    ],
    dtype=np.float64,
) / 2.0


def frustum_corners(rect: np.ndarray, near: float, far: float, view: CameraView) -> np.ndarray:
    """The 8 lidar-frame corners of the frustum segment of ``rect`` between camera depths
    ``near`` and ``far``, (8, 3); corners 0-3 at ``near``, 4-7 at ``far`` (FnP order)."""
    lo = np.array([rect[0], rect[1], near], dtype=np.float64)
    hi = np.array([rect[2], rect[3], far], dtype=np.float64)
    uvd = (hi - lo)[None] * _FRUSTUM_TEMPLATE + (hi + lo)[None] / 2.0
    return _pixels_to_lidar(uvd[:, :2], uvd[:, 2], view.pix2lidar)


def project_corners_rect(corners: np.ndarray, camera: Camera) -> np.ndarray:
    """FnP's projected 2D box of 3D corners ``(N, 8, 3)``: project every corner (depth clamped to
    ``FNP_DEPTH_EPS``), clamp to the image, take min/max. Returns ``(N, 4)`` rects."""
    uv, _ = lidar_to_pixels(corners, camera)
    u = np.clip(uv[..., 0], 0.0, float(camera.width))
    v = np.clip(uv[..., 1], 0.0, float(camera.height))
    return np.stack([u.min(axis=-1), v.min(axis=-1), u.max(axis=-1), v.max(axis=-1)], axis=-1)
