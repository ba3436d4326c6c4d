"""Rotations in pure numpy: quaternions, rotation matrices and yaw.

Quaternions follow the nuScenes / pyquaternion convention: scalar first ``(w, x, y, z)``,
Hamilton product, active rotation (``R(q) @ v`` rotates ``v``). Angles are radians; yaw is the
rotation about +z measured from +x towards +y (the box convention of
:mod:`labelfactory.geometry.boxes`).

:func:`quaternion_yaw` reproduces the devkit's ``quaternion_yaw(Quaternion(q))`` step by step
(pyquaternion's normalisation rule and its 4x4 product-matrix construction of the rotation
matrix), so on the same numpy build its yaw is bit-identical to the devkit's.
"""

from __future__ import annotations

import numpy as np

_CHUNK = 65536  # rows per batch of 4x4 products in quaternion_yaw, bounds the temporary memory


def _rowwise_dot(a: np.ndarray) -> np.ndarray:
    """``a[i] . a[i]`` with numpy's dot kernel (as ``np.dot`` / ``np.linalg.norm`` use). (N, K) -> (N,)."""
    return (a[:, None, :] @ a[:, :, None])[:, 0, 0]


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions. ``q`` (..., 4) as (w, x, y, z) -> (..., 3, 3).

    Quaternions are normalised first; a non-finite or zero-norm quaternion (or a last axis other
    than 4) raises ``ValueError``.
    """
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True) if q.shape[-1:] == (4,) else None
    if norm is None or np.any(~np.isfinite(norm)) or np.any(norm < 1e-12):
        raise ValueError(f"quaternions must be finite, non-zero (..., 4) arrays (w, x, y, z), got shape {q.shape}")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) with ``w >= 0`` of rotation matrices. (..., 3, 3) -> (..., 4).

    Shepperd's method: each matrix divides by the largest of ``4 w^2, 4 x^2, 4 y^2, 4 z^2``
    (ties: the first), so it is stable for every rotation.
    """
    m = np.asarray(rot, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be (..., 3, 3) arrays, got shape {m.shape}")
    lead = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    r00, r11, r22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    trace = np.trace(m, axis1=1, axis2=2)
    pivot = np.argmax(np.stack([trace, r00, r11, r22], axis=1), axis=1)
    r21, r12 = m[:, 2, 1], m[:, 1, 2]
    r02, r20 = m[:, 0, 2], m[:, 2, 0]
    r10, r01 = m[:, 1, 0], m[:, 0, 1]
    q = np.empty((m.shape[0], 4))
    for k in range(4):
        sel = pivot == k
        if not sel.any():
            continue
        a00, a11, a22 = r00[sel], r11[sel], r22[sel]
        a21, a12, a02, a20, a10, a01 = r21[sel], r12[sel], r02[sel], r20[sel], r10[sel], r01[sel]
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + trace[sel])
            comps = (0.25 * s, (a21 - a12) / s, (a02 - a20) / s, (a10 - a01) / s)
        elif k == 1:
            s = 2.0 * np.sqrt(1.0 + a00 - a11 - a22)
            comps = ((a21 - a12) / s, 0.25 * s, (a01 + a10) / s, (a02 + a20) / s)
        elif k == 2:
            s = 2.0 * np.sqrt(1.0 - a00 + a11 - a22)
            comps = ((a02 - a20) / s, (a01 + a10) / s, 0.25 * s, (a12 + a21) / s)
        else:
            s = 2.0 * np.sqrt(1.0 - a00 - a11 + a22)
            comps = ((a10 - a01) / s, (a02 + a20) / s, (a12 + a21) / s, 0.25 * s)
        q[sel] = np.stack(comps, axis=1)
    q /= np.sqrt(_rowwise_dot(q))[:, None]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(lead + (4,))


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (rad) of rotations given as quaternions ``(w, x, y, z)``, ``(N, 4) -> (N,)``.

    Like the devkit: the yaw is ``atan2`` of the rotated x axis projected into the xy plane.
    Non-unit quaternions are normalised first unless ``|1 - |q|^2| < 1e-14`` (pyquaternion's
    ``is_unit``); the zero quaternion gives the zero matrix and yaw 0.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    out = np.empty(q.shape[0])
    for start in range(0, q.shape[0], _CHUNK):
        out[start : start + _CHUNK] = _quaternion_yaw_chunk(q[start : start + _CHUNK])
    return out


def _quaternion_yaw_chunk(q: np.ndarray) -> np.ndarray:
    sum_sq = _rowwise_dot(q)
    norm = np.sqrt(sum_sq)
    renorm = (np.abs(1.0 - sum_sq) >= 1e-14) & (norm > 0)
    q = np.where(renorm[:, None], q / np.where(renorm, norm, 1.0)[:, None], q)
    a, b, c, d = q.T
    # pyquaternion: R = (Q(q) @ Qbar(q).conj().T)[1:, 1:]; we need its first column.
    q_matrix = np.stack(
        [np.stack(r, -1) for r in ((a, -b, -c, -d), (b, a, -d, c), (c, d, a, -b), (d, -c, b, a))], -2
    )
    q_bar = np.stack(
        [np.stack(r, -1) for r in ((a, -b, -c, -d), (b, a, d, -c), (c, -d, a, b), (d, c, -b, a))], -2
    )
    product = q_matrix @ np.swapaxes(q_bar, -1, -2)
    return np.arctan2(product[:, 2, 1], product[:, 1, 1])


def yaw_to_quaternion(yaw: np.ndarray) -> np.ndarray:
    """Quaternions ``(w, 0, 0, z)`` of rotations about +z by ``yaw`` (rad). ``(N,) -> (N, 4)``."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64).reshape(-1)
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], axis=-1)


def yaw_of(rot: np.ndarray) -> np.ndarray:
    """Heading of rotation matrices: angle of the rotated +x axis about +z. (..., 3, 3) -> (...,).

    Equals pyquaternion's ``yaw_pitch_roll[0]`` (the nuScenes devkit's box yaw).
    """
    rot = np.asarray(rot, dtype=np.float64)
    return np.arctan2(rot[..., 1, 0], rot[..., 0, 0])
