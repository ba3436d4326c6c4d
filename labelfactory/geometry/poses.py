"""Rigid poses: 4x4 homogeneous transforms ``T`` with ``p_to = T @ p_from`` (metres).

Rotations are given as quaternions ``(w, x, y, z)`` (:mod:`labelfactory.geometry.rotations`).
"""

from __future__ import annotations

import numpy as np

from labelfactory.geometry.rotations import quaternion_to_matrix


def pose_matrix(translation: np.ndarray, rotation_wxyz: np.ndarray) -> np.ndarray:
    """4x4 pose from a translation (3,) in metres and a quaternion (4,) (w, x, y, z)."""
    t = np.asarray(translation, dtype=np.float64)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"translation must be 3 finite floats, got {t.tolist()}")
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(rotation_wxyz)
    T[:3, 3] = t
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (uses R^T, exact for orthonormal R)."""
    T = np.asarray(T, dtype=np.float64)
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv
