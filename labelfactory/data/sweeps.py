"""Multi-sweep LiDAR: past sweeps accumulated into a keyframe's lidar frame, with a time lag.

The math is nuscenes-devkit's ``LidarPointCloud.from_file_multisweep`` (``nsweeps`` clouds in
all, the keyframe first, then its past sweeps newest first), vectorised in numpy:

* each cloud, as read by :func:`~labelfactory.data.frame.read_points` (validated, points beyond
  the format's ``max_range`` dropped), goes through ``remove_close(1.0)``: points with
  ``|x| < 1 m`` and ``|y| < 1 m`` in the cloud's own sensor frame are removed, **before** any
  transform (the keyframe's too);
* a past sweep's points ``p`` (metres, its sensor frame) become ``sweep2lidar @ p`` in the
  keyframe's lidar frame, with ``sweep2lidar = inv(lidar2ego_key) @ inv(ego2global_key) @
  ego2global_sweep @ lidar2ego_sweep`` (:func:`sweep_to_keyframe`: its own ego pose and
  calibration, the devkit's ``ref_from_car @ car_from_global @ global_from_car @ car_from_current``);
  the keyframe's transform is the identity (the devkit's product of its pose and the pose's
  inverse, equal to it up to rounding);
* the time lag of a cloud is ``1e-6 * t_key - 1e-6 * t_sweep`` seconds (timestamps in
  microseconds), so keyframe points have lag 0 and older sweeps a positive lag.

Only ``x, y, z`` are transformed; the other values of a point (intensity, ring) are kept (the
devkit keeps ``x, y, z, intensity``; its time channel is the lag here). The
points are float32 as read (the transform runs in float64 and is rounded back, as the devkit's
``transform`` does); the lags are float64.

A frame read with ``dataset.sweeps = 1`` is not accumulated at all: its points are the keyframe
file as read, without ``remove_close`` (what every stage read before sweeps existed).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from labelfactory.data.checks import check_lidar_file
from labelfactory.errors import DataError
from labelfactory.geometry.poses import invert_pose

#: metres; ``remove_close`` radius of ``from_file_multisweep`` (its ``min_distance``).
MIN_DISTANCE = 1.0


@dataclass(frozen=True)
class Sweep:
    """One past LiDAR sweep of a keyframe.

    ``lidar_path``: its point file (the keyframe's LiDAR format). ``timestamp``: microseconds.
    ``sweep2lidar``: (4, 4), ``p_keyframe_lidar = sweep2lidar @ p_sweep_sensor`` (metres).
    """

    lidar_path: str
    timestamp: int
    sweep2lidar: np.ndarray

    def __post_init__(self) -> None:
        T = np.asarray(self.sweep2lidar, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DataError(f"sweep2lidar must be a finite 4x4 matrix, got shape {T.shape}", where=self.lidar_path,
                            fix="check the ego pose and calibration of this sweep")
        object.__setattr__(self, "sweep2lidar", T)
        object.__setattr__(self, "timestamp", int(self.timestamp))


def sweep_to_keyframe(lidar2ego_key: np.ndarray, ego2global_key: np.ndarray, lidar2ego_sweep: np.ndarray,
                      ego2global_sweep: np.ndarray) -> np.ndarray:
    """(4, 4) sweep sensor -> keyframe lidar through the global frame (all arguments (4, 4) poses)."""
    return invert_pose(lidar2ego_key) @ invert_pose(ego2global_key) @ ego2global_sweep @ lidar2ego_sweep


def remove_close(points: np.ndarray, radius: float = MIN_DISTANCE) -> np.ndarray:
    """The rows of ``points`` (P, C) outside the square ``|x| < radius and |y| < radius`` (metres)."""
    close = (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)
    return points[~close]


def time_lag(key_timestamp: int, timestamp: int) -> float:
    """Seconds from a sweep at ``timestamp`` to the keyframe at ``key_timestamp`` (both microseconds)."""
    return 1e-6 * key_timestamp - 1e-6 * timestamp


def accumulate(key_points: np.ndarray, key_timestamp: int, sweeps: Sequence[Sweep],
               sweep_points: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The keyframe's points and its ``sweeps``' in the keyframe's lidar frame (module docstring).

    ``key_points`` / ``sweep_points[i]``: (P_i, C) float32 clouds as read, each in its own sensor
    frame (``sweep_points[i]`` is the file of ``sweeps[i]``). Returns ``(points (P, C) float32,
    lag (P,) float64 seconds)``: the keyframe's points first, then each sweep's in the order given.
    """
    if len(sweeps) != len(sweep_points):
        raise ValueError(f"{len(sweeps)} sweeps but {len(sweep_points)} point clouds")
    clouds = [remove_close(key_points)]
    lags = [np.zeros(clouds[0].shape[0])]
    for sweep, raw in zip(sweeps, sweep_points):
        pts = remove_close(raw).copy()
        T = sweep.sweep2lidar
        pts[:, :3] = pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        clouds.append(pts)
        lags.append(np.full(pts.shape[0], time_lag(key_timestamp, sweep.timestamp)))
    return np.concatenate(clouds, axis=0), np.concatenate(lags)


def check_sweep_files(paths: Iterable[str | Path], fmt: str, sweeps: int, where: str | Path) -> None:
    """Raise one :class:`~labelfactory.errors.DataError` at ``where`` when past-sweep files are
    missing: how many of them, the first three by path and ``dataset.sweeps`` (``sweeps``, what the
    frame asked for); each present one gets :func:`~labelfactory.data.checks.check_lidar_file`
    (whole point records)."""
    paths = [Path(p) for p in paths]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        shown = ", ".join(missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
        raise DataError(f"{len(missing)} of the {len(paths)} past LiDAR sweep files this frame accumulates "
                        f"(dataset.sweeps = {sweeps}) are missing: {shown}", where=where,
                        fix="copy the sweep files (nuScenes: the sweeps/LIDAR_TOP/ folder) into the dataset, "
                            "or set dataset.sweeps = 1")
    for path in paths:
        check_lidar_file(path, fmt)
