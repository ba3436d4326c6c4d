"""The sensor rig: the real nuScenes calibration of log n015-2018-07-24-11-22-45+0800.

Extrinsics are copied from that log's ``calibrated_sensor`` records (sensor -> ego, translation
in metres, rotation quaternion (w, x, y, z)); intrinsics are its 1600x900 camera matrices, scaled
to the requested image size. Frames: ego x forward, y left, z up; LIDAR_TOP x right, y forward,
z up (nuScenes); cameras OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labelfactory.geometry.poses import pose_matrix

#: Image size of the real intrinsics below, pixels.
REAL_SIZE = (1600, 900)

LIDAR_TOP = ((0.9437130094, 0.0, 1.8402299881), (0.7077955119, -0.0064922419, 0.0106462146, -0.7063073143))

#: channel -> (translation, rotation (w, x, y, z), (fx, fy, cx, cy) at 1600x900)
CAMERAS: dict[str, tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]] = {
    "CAM_FRONT": ((1.7007912397, 0.015945632, 1.5109575987),
                  (0.4998015431, -0.5030316163, 0.4997798114, -0.4973708382),
                  (1266.417203, 1266.417203, 816.26702, 491.507066)),
    "CAM_FRONT_RIGHT": ((1.5508477688, -0.4934048057, 1.4957480431),
                        (0.2060347929, -0.202694054, 0.6824507837, -0.6713610894),
                        (1260.847445, 1260.847445, 807.968245, 495.334427)),
    "CAM_FRONT_LEFT": ((1.5238779783, 0.49463135, 1.5093282461),
                       (0.675726504, -0.6736266528, 0.2121401486, -0.2112282692),
                       (1272.597947, 1272.597947, 826.615493, 479.751654)),
    "CAM_BACK": ((0.0283260308, 0.0034513676, 1.5791034698),
                 (0.5037872666, -0.497402498, -0.4941850225, 0.5045496097),
                 (809.220991, 809.220991, 829.2196, 481.778424)),
    "CAM_BACK_LEFT": ((1.0356910229, 0.4847950339, 1.5909701586),
                      (0.6924185586, -0.7031619418, -0.1164834303, 0.1120331814),
                      (1256.741481, 1256.741481, 792.112574, 492.775747)),
    "CAM_BACK_RIGHT": ((1.0148781538, -0.4805682302, 1.5623954535),
                       (0.1228098002, -0.1324008418, -0.7004305823, 0.6904960314),
                       (1259.513741, 1259.513741, 807.252905, 501.195799)),
}


@dataclass(frozen=True)
class CameraSpec:
    """One camera: ``K`` (3, 3) pixels, ``cam2ego`` (4, 4), image ``width`` x ``height`` pixels."""

    channel: str
    K: np.ndarray
    cam2ego: np.ndarray
    width: int
    height: int
    translation: tuple[float, ...]
    rotation: tuple[float, ...]


@dataclass(frozen=True)
class Rig:
    """LIDAR_TOP pose ``lidar2ego`` (4, 4) and the six cameras in devkit order."""

    lidar2ego: np.ndarray
    lidar_translation: tuple[float, ...]
    lidar_rotation: tuple[float, ...]
    cameras: tuple[CameraSpec, ...]


def scaled_intrinsics(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> np.ndarray:
    """The 1600x900 camera matrix resampled to ``width`` x ``height`` (pixel-centre convention)."""
    sx, sy = width / REAL_SIZE[0], height / REAL_SIZE[1]
    return np.array([[fx * sx, 0.0, (cx + 0.5) * sx - 0.5], [0.0, fy * sy, (cy + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])


def make_rig(width: int, height: int) -> Rig:
    """The nuScenes rig with intrinsics for ``width`` x ``height`` images."""
    cams = tuple(
        CameraSpec(name, scaled_intrinsics(*k, width, height), pose_matrix(t, q), width, height, t, q)
        for name, (t, q, k) in CAMERAS.items()
    )
    return Rig(pose_matrix(*LIDAR_TOP), LIDAR_TOP[0], LIDAR_TOP[1], cams)
