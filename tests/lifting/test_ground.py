"""Ground estimation: plane, relief, ground masks and degenerate input."""

from __future__ import annotations

import numpy as np
import pytest

from labelfactory.errors import DataError
from labelfactory.lifting.ground import GroundParams, estimate_ground, flat_ground
from tests.lifting.scene import GROUND_Z, box_on_ground, simulate_lidar


def test_flat_ground_under_objects():
    boxes = [box_on_ground(12, 2, 4.5, 1.9, 1.6, 0.3), box_on_ground(20, -4, 0.6, 0.6, 1.8, 0.0),
             box_on_ground(30, 6, 10, 2.5, 3.2, 1.2)]
    pts = simulate_lidar(np.stack(boxes), noise=0.02)
    g = estimate_ground(pts)
    assert g.fitted
    probe = np.array([[10.0, 0.0], [25.0, -5.0], [40.0, 10.0]])
    np.testing.assert_allclose(g.height_at(probe), GROUND_Z, atol=0.1)
    on_ground = np.abs(pts[:, 2] - GROUND_Z) < 0.05
    mask = g.is_ground(pts)
    assert mask[on_ground].mean() > 0.99
    object_points = pts[:, 2] > GROUND_Z + 0.4
    assert not mask[object_points].any()


def test_sloped_ground_is_followed():
    pts = simulate_lidar(np.zeros((0, 7)))
    pts[:, 2] += 0.04 * pts[:, 0]  # a 4 % slope along x
    g = estimate_ground(pts)
    xy = np.array([[10.0, 0.0], [30.0, 3.0]])
    np.testing.assert_allclose(g.height_at(xy), GROUND_Z + 0.04 * xy[:, 0], atol=0.15)


def test_too_few_points_fall_back_to_a_flat_plane():
    pts = np.array([[5.0, 0.0, -1.7], [6.0, 1.0, -1.8], [7.0, 0.0, -1.75]])
    g = estimate_ground(pts)
    assert not g.fitted
    assert g.height_at(np.array([3.0, 4.0])) == pytest.approx(np.percentile(pts[:, 2], 5))


def test_flat_ground_model():
    g = flat_ground(-1.5, tolerance=0.2)
    assert g.is_ground(np.array([[0.0, 0.0, -1.35], [1.0, 1.0, -1.25]])).tolist() == [True, False]


def test_non_finite_points_raise():
    pts = simulate_lidar(np.zeros((0, 7)))
    pts[3, 1] = np.nan
    with pytest.raises(DataError, match="NaN"):
        estimate_ground(pts, GroundParams(), where="sweep.bin")
