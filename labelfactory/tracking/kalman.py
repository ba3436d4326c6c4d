"""Constant-velocity Kalman filter and Rauch-Tung-Striebel smoother in the BEV plane (numpy).

State ``[x, y, vx, vy]`` (m, m/s) in the global frame; the measurement is the BEV centre
``[x, y]`` (m). Motion: ``x' = x + vx dt`` with white-noise acceleration of standard deviation
``accel_std`` (m/s^2) on each axis (process noise ``q * [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]`` per
axis); measurement noise ``meas_std`` (m) per axis. A new track starts at its first centre with
zero velocity of standard deviation ``init_speed_std`` (m/s).

:func:`smooth` runs the filter forward over a time series (``None`` = no measurement at that time:
predict only) and the RTS pass backward; it returns the smoothed means and covariances at every
time, so gap frames get interpolated states. Each measurement may carry its own noise: ``noise[k]``
multiplies ``meas_std`` at time k (a less trusted box moves the trajectory less).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class MotionModel:
    """Noise levels of the constant-velocity model (see the module doc for units)."""

    accel_std: float = 2.0
    meas_std: float = 0.5
    init_speed_std: float = 10.0

    def transition(self, dt: float) -> np.ndarray:
        """F (4, 4) for a step of ``dt`` seconds."""
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        return F

    def process_noise(self, dt: float) -> np.ndarray:
        """Q (4, 4) for a step of ``dt`` seconds."""
        q = self.accel_std ** 2
        a, b, c = dt ** 4 / 4.0, dt ** 3 / 2.0, dt ** 2
        Q = np.zeros((4, 4))
        Q[0, 0] = Q[1, 1] = a * q
        Q[0, 2] = Q[2, 0] = Q[1, 3] = Q[3, 1] = b * q
        Q[2, 2] = Q[3, 3] = c * q
        return Q

    @property
    def R(self) -> np.ndarray:
        return np.eye(2) * self.meas_std ** 2

    def initial(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean (4,) and covariance (4, 4) of a track born at centre ``xy`` (2,)."""
        x = np.array([xy[0], xy[1], 0.0, 0.0], dtype=np.float64)
        P = np.diag([self.meas_std ** 2, self.meas_std ** 2, self.init_speed_std ** 2, self.init_speed_std ** 2])
        return x, P


def predict(model: MotionModel, x: np.ndarray, P: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Prior mean and covariance ``dt`` seconds later."""
    F = model.transition(dt)
    return F @ x, F @ P @ F.T + model.process_noise(dt)


def innovation_cov(model: MotionModel, P: np.ndarray, noise: float = 1.0) -> np.ndarray:
    """S = H P H^T + R (2, 2): covariance of the predicted centre measurement; ``noise`` scales
    the measurement's standard deviation."""
    return H @ P @ H.T + model.R * noise ** 2


def update(model: MotionModel, x: np.ndarray, P: np.ndarray, z: np.ndarray,
           noise: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Posterior after measuring centre ``z`` (2,) with ``noise`` x ``meas_std`` (Joseph form keeps P
    symmetric positive)."""
    S = innovation_cov(model, P, noise)
    K = P @ H.T @ np.linalg.inv(S)
    x = x + K @ (np.asarray(z, dtype=np.float64) - H @ x)
    I_KH = np.eye(4) - K @ H
    P = I_KH @ P @ I_KH.T + K @ (model.R * noise ** 2) @ K.T
    return x, P


def smooth(model: MotionModel, times: np.ndarray, centres: list[np.ndarray | None],
           noise: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """RTS-smoothed states at ``times`` (T,) seconds, increasing; ``centres[k]`` the measured centre
    (2,) at ``times[k]`` or None; ``noise`` (T,) the factor on ``meas_std`` of each measurement
    (default 1). The first entry must be measured. Returns means (T, 4) and covariances (T, 4, 4)."""
    if centres[0] is None:
        raise ValueError("the first time of a track must have a measurement")
    n = len(times)
    noise = np.ones(n) if noise is None else np.asarray(noise, dtype=np.float64)
    xf, Pf = np.zeros((n, 4)), np.zeros((n, 4, 4))
    xp, Pp = np.zeros((n, 4)), np.zeros((n, 4, 4))
    x, P = model.initial(centres[0])
    P[:2, :2] *= noise[0] ** 2
    xp[0], Pp[0] = x, P
    for k in range(n):
        if k:
            x, P = predict(model, x, P, float(times[k] - times[k - 1]))
            xp[k], Pp[k] = x, P
        if centres[k] is not None and k:
            x, P = update(model, x, P, centres[k], float(noise[k]))
        xf[k], Pf[k] = x, P
    xs, Ps = xf.copy(), Pf.copy()
    for k in range(n - 2, -1, -1):
        F = model.transition(float(times[k + 1] - times[k]))
        G = Pf[k] @ F.T @ np.linalg.inv(Pp[k + 1])
        xs[k] = xf[k] + G @ (xs[k + 1] - xp[k + 1])
        Ps[k] = Pf[k] + G @ (Ps[k + 1] - Pp[k + 1]) @ G.T
    return xs, Ps
