"""Boxes and velocities between a frame's LiDAR frame and the global frame.

``lidar2global = ego2global @ lidar2ego`` (full 4x4 poses of :class:`labelfactory.data.frame.Frame`).
Boxes move with :func:`labelfactory.geometry.boxes.transform_boxes` (centre by the full transform,
yaw by the rotation's heading); velocities (m/s, BEV) rotate only, as the devkit expresses a
global velocity in the LiDAR frame (no ego-motion compensation).
"""

from __future__ import annotations

import numpy as np

from labelfactory.geometry.boxes import transform_boxes
from labelfactory.geometry.poses import invert_pose


def lidar2global(ego2global: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """(4, 4) transform taking LiDAR-frame points to the global frame."""
    return np.asarray(ego2global, dtype=np.float64) @ np.asarray(lidar2ego, dtype=np.float64)


def to_global(boxes: np.ndarray, l2g: np.ndarray) -> np.ndarray:
    """LiDAR-frame boxes (N, 7) -> global-frame boxes (N, 7)."""
    return transform_boxes(boxes, l2g)


def to_lidar(boxes: np.ndarray, l2g: np.ndarray) -> np.ndarray:
    """Global-frame boxes (N, 7) -> the LiDAR frame of the frame whose pose is ``l2g``."""
    return transform_boxes(boxes, invert_pose(l2g))


def velocity_to_lidar(velocity: np.ndarray, l2g: np.ndarray) -> np.ndarray:
    """Global BEV velocities (N, 2) m/s -> the LiDAR frame (N, 2) (rotation only, vz = 0)."""
    v = np.zeros((len(velocity), 3))
    v[:, :2] = velocity
    return (v @ np.asarray(l2g, dtype=np.float64)[:3, :3])[:, :2]
