"""Quaternions, rotation matrices, yaw and rigid poses (``labelfactory.geometry.rotations``,
``labelfactory.geometry.poses``)."""

from __future__ import annotations

import numpy as np
import pytest

from labelfactory.geometry.boxes import rotation_z
from labelfactory.geometry.poses import invert_pose, pose_matrix
from labelfactory.geometry.rotations import (
    matrix_to_quaternion,
    quaternion_to_matrix,
    quaternion_yaw,
    yaw_of,
    yaw_to_quaternion,
)


def test_quaternions():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quaternion_to_matrix(q)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    for qi, Ri in zip(q, R):
        back = matrix_to_quaternion(Ri)
        np.testing.assert_allclose(back, qi * np.sign(qi[0]), atol=1e-12)
    half = np.pi / 8
    quarter_turn = quaternion_to_matrix([np.cos(half), 0, 0, np.sin(half)])
    np.testing.assert_allclose(quarter_turn, rotation_z(np.array(np.pi / 4)), atol=1e-15)
    assert yaw_of(rotation_z(np.array(2.5))) == pytest.approx(2.5)
    with pytest.raises(ValueError):
        quaternion_to_matrix([0, 0, 0, 0])


def test_poses():
    T = pose_matrix([1.0, 2.0, 3.0], [0.9, 0.1, -0.3, 0.2])
    np.testing.assert_allclose(invert_pose(T) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert_pose(T), np.linalg.inv(T), atol=1e-12)


def test_quaternion_helpers():
    rng = np.random.default_rng(0)
    yaw = rng.uniform(-np.pi, np.pi, 50)
    np.testing.assert_allclose(quaternion_yaw(yaw_to_quaternion(yaw)), yaw, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(yaw_to_quaternion(yaw)), rotation_z(yaw), atol=1e-12)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    np.testing.assert_allclose(matrix_to_quaternion(quaternion_to_matrix(q)), q, atol=1e-12)
    assert quaternion_yaw(np.zeros((1, 4))).tolist() == [0.0]  # pyquaternion's zero quaternion


def test_matrix_to_quaternion_batched_equals_one_at_a_time():
    """Every pivot branch (large w, x, y, z) and the (3, 3) / (N, 3, 3) / (A, B, 3, 3) shapes give
    the same bits: the synthetic dataset's poses go through the (3, 3) form."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=(400, 4))
    q[:100, 0] *= 50
    q[100:200, 1] *= 50
    q[200:300, 2] *= 50
    q[300:, 3] *= 50
    R = quaternion_to_matrix(q)
    batched = matrix_to_quaternion(R)
    single = np.stack([matrix_to_quaternion(r) for r in R])
    assert batched.shape == (400, 4) and np.array_equal(batched, single)
    assert np.array_equal(matrix_to_quaternion(R.reshape(20, 20, 3, 3)), batched.reshape(20, 20, 4))
    assert (batched[:, 0] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(batched, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(batched, q / np.linalg.norm(q, axis=1, keepdims=True) * np.sign(q[:, :1]),
                               atol=1e-12)
    with pytest.raises(ValueError, match="3, 3"):
        matrix_to_quaternion(np.eye(4))


def test_quaternion_to_matrix_refuses_bad_quaternions():
    for bad in ([np.nan, 0, 0, 1], [1e-13, 0, 0, 0], [1.0, 0.0, 0.0]):
        with pytest.raises(ValueError, match=r"\(w, x, y, z\)"):
            quaternion_to_matrix(bad)
    assert quaternion_to_matrix(np.tile([2.0, 0, 0, 0], (2, 3, 1))).shape == (2, 3, 3, 3)


def test_quaternion_yaw_follows_pyquaternion_unit_rule():
    """Within 1e-14 of unit norm the quaternion is used as is, beyond it normalised first; the
    yaw is that of the rotated x axis (tilted rotations included)."""
    yaw = np.array([0.3, -2.0, 3.0])
    q = yaw_to_quaternion(yaw)
    np.testing.assert_allclose(quaternion_yaw(q * 3.0), yaw, atol=1e-12)
    tilt = quaternion_to_matrix([np.cos(0.2), np.sin(0.2), 0.0, 0.0])  # roll 0.4 rad
    tilted = rotation_z(yaw) @ tilt
    np.testing.assert_allclose(quaternion_yaw(matrix_to_quaternion(tilted)), yaw_of(tilted), atol=1e-12)
    assert quaternion_yaw(np.zeros((70000, 4))).shape == (70000,)  # more than one chunk
