"""The constant-velocity Kalman filter against hand-computed numbers, and the RTS smoother."""

from __future__ import annotations

import numpy as np
import pytest

from labelfactory.tracking.kalman import MotionModel, predict, smooth, update


def test_predict_and_update_match_a_hand_computed_step():
    m = MotionModel(accel_std=1.0, meas_std=1.0, init_speed_std=2.0)
    x, P = m.initial(np.array([0.0, 0.0]))
    np.testing.assert_allclose(P, np.diag([1.0, 1.0, 4.0, 4.0]))
    x, P = predict(m, x, P, 1.0)
    # per axis: F P F^T = [[1 + 4, 4], [4, 4]]; Q = [[1/4, 1/2], [1/2, 1]]
    np.testing.assert_allclose(P[0, 0], 5.25)
    np.testing.assert_allclose(P[0, 2], 4.5)
    np.testing.assert_allclose(P[2, 2], 5.0)
    np.testing.assert_allclose(x, 0.0)
    x, P = update(m, x, P, np.array([2.0, 0.0]))
    # gain per axis: K = [5.25, 4.5] / (5.25 + 1) -> x = 2 K
    np.testing.assert_allclose(x, [2 * 5.25 / 6.25, 0.0, 2 * 4.5 / 6.25, 0.0])
    np.testing.assert_allclose(P[0, 0], 5.25 - 5.25 ** 2 / 6.25)
    np.testing.assert_allclose(P[2, 2], 5.0 - 4.5 ** 2 / 6.25)
    np.testing.assert_allclose(P, P.T)


def test_smoother_recovers_a_constant_velocity_through_a_gap():
    m = MotionModel(accel_std=0.1, meas_std=0.05)
    times = np.arange(10) * 0.5
    centres = [np.array([3.0 * t, 1.0 - 2.0 * t]) for t in times]
    centres[4] = centres[5] = None
    xs, Ps = smooth(m, times, centres)
    np.testing.assert_allclose(xs[:, 2], 3.0, atol=0.05)
    np.testing.assert_allclose(xs[:, 3], -2.0, atol=0.05)
    np.testing.assert_allclose(xs[4, :2], [6.0, -3.0], atol=0.05)  # the gap frame is interpolated
    assert Ps[4, 0, 0] > Ps[2, 0, 0], "a gap frame is less certain than a measured one"


def test_smoother_needs_a_first_measurement():
    with pytest.raises(ValueError, match="first time"):
        smooth(MotionModel(), np.arange(2.0), [None, np.zeros(2)])
