"""Quaternion helpers for the nuScenes formats (scalar-first ``(w, x, y, z)``, as pyquaternion).

:func:`quaternion_yaw` reproduces the devkit's ``quaternion_yaw(Quaternion(q))`` step by step
(pyquaternion's normalisation rule and its 4x4 product-matrix construction of the rotation
matrix), so on the same numpy build the yaw is bit-identical to the devkit's.
"""

from __future__ import annotations

import numpy as np

_CHUNK = 65536  # rows per batch of 4x4 products, bounds the temporary memory


def _rowwise_dot(a: np.ndarray) -> np.ndarray:
    """``a[i] . a[i]`` with numpy's dot kernel (as ``np.dot`` / ``np.linalg.norm`` use). (N, K) -> (N,)."""
    return (a[:, None, :] @ a[:, :, None])[:, 0, 0]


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


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions ``(w, x, y, z)`` (normalised first). ``(N, 4) -> (N, 3, 3)``."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    if np.any(norm == 0):
        raise ValueError("zero quaternion has no rotation")
    w, x, y, z = (q / norm[:, None]).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Quaternions ``(w, x, y, z)`` with ``w >= 0`` of rotation matrices. ``(N, 3, 3) -> (N, 4)``.

    Shepperd's method: each row uses the largest of ``w, x, y, z`` as pivot, so it is stable for
    every rotation (no division by a small number).
    """
    m = np.asarray(rot, dtype=np.float64).reshape(-1, 3, 3)
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([trace, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    pivot = np.argmax(diag, axis=1)
    q = np.empty((m.shape[0], 4))
    # 4 |q_k|^2 = 1 + 2 diag_k - trace (with diag_0 = trace), evaluated for the pivot k.
    s = np.sqrt(np.maximum(1.0 + 2.0 * diag[np.arange(m.shape[0]), pivot] - trace, 1e-300)) * 2.0  # s = 4 |q_k|
    r21, r12 = m[:, 2, 1], m[:, 1, 2]
    r02, r20 = m[:, 0, 2], m[:, 2, 0]
    r10, r01 = m[:, 1, 0], m[:, 0, 1]
    cases = {
        0: (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s),
        1: ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s),
        2: ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s),
        3: ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s),
    }
    for k, comps in cases.items():
        sel = pivot == k
        if sel.any():
            q[sel] = np.stack([c[sel] for c in comps], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)
