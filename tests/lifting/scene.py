"""Hand-built scenes for the lifting tests: a pinhole camera, a flat ground and boxes, seen by a
ray-cast spinning LiDAR (so occlusion and the ground shadow behind objects are real)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from labelfactory.data.frame import Camera
from labelfactory.geometry.projection import box_to_image_rect
from labelfactory.schemas import DETECTIONS_2D

SENSOR_HEIGHT = 1.8  # lidar above the ground, metres -> ground at z = -1.8
GROUND_Z = -SENSOR_HEIGHT


def forward_camera(name: str = "CAM", yaw: float = 0.0, width: int = 1280, height: int = 720, f: float = 700.0) -> Camera:
    """A camera 0.3 m below the lidar looking along lidar direction ``yaw`` (radians)."""
    c, s = np.cos(yaw), np.sin(yaw)
    # camera axes in the lidar frame: x right, y down, z forward
    z_axis = np.array([c, s, 0.0])
    x_axis = np.array([s, -c, 0.0])
    y_axis = np.array([0.0, 0.0, -1.0])
    R = np.stack([x_axis, y_axis, z_axis])  # lidar -> camera rotation
    centre = np.array([0.0, 0.0, -0.3])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ centre
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    return Camera(name, f"{name}.png", K, T, width, height)


def _ray_box_t(dirs: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Entry distance along unit rays from the origin into a box (inf when missed), (R,)."""
    c, s = np.cos(box[6]), np.sin(box[6])
    o = -box[:3]
    o_loc = np.array([o[0] * c + o[1] * s, -o[0] * s + o[1] * c, o[2]])
    d_loc = np.stack([dirs[:, 0] * c + dirs[:, 1] * s, -dirs[:, 0] * s + dirs[:, 1] * c, dirs[:, 2]], axis=1)
    half = box[3:6] / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o_loc) / d_loc
        t2 = (half - o_loc) / d_loc
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    t_in = np.minimum(t1, t2).max(axis=1)
    t_out = np.maximum(t1, t2).min(axis=1)
    return np.where((t_out >= t_in) & (t_in > 0), t_in, np.inf)


def simulate_lidar(boxes: np.ndarray, beams: int = 32, fov_deg: tuple[float, float] = (-25.0, 5.0),
                   azimuth_step_deg: float = 0.25, azimuth_range_deg: tuple[float, float] = (-70.0, 70.0),
                   max_range: float = 80.0, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """Returns (P, 4) x, y, z, intensity of a spinning LiDAR at the origin over a flat ground at
    ``GROUND_Z`` and the given boxes (nearest hit per ray)."""
    elev = np.deg2rad(np.linspace(fov_deg[0], fov_deg[1], beams))
    azim = np.deg2rad(np.arange(azimuth_range_deg[0], azimuth_range_deg[1], azimuth_step_deg))
    e, a = np.meshgrid(elev, azim, indexing="ij")
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    t = np.where(dirs[:, 2] < -1e-6, GROUND_Z / np.minimum(dirs[:, 2], -1e-6), np.inf)
    for box in np.asarray(boxes, dtype=np.float64).reshape(-1, 7):
        t = np.minimum(t, _ray_box_t(dirs, box))
    hit = t < max_range
    pts = dirs[hit] * t[hit, None]
    if noise > 0:
        pts = pts + np.random.default_rng(seed).normal(0.0, noise, pts.shape)
    return np.concatenate([pts, np.ones((pts.shape[0], 1))], axis=1).astype(np.float32)


def box_on_ground(x: float, y: float, l: float, w: float, h: float, yaw: float) -> np.ndarray:
    """A box (7,) standing on the ground."""
    return np.array([x, y, GROUND_Z + h / 2.0, l, w, h, yaw])


def rect_of(box: np.ndarray, camera: Camera) -> np.ndarray:
    """The 2D box (4,) of a 3D box in ``camera`` (its in-image silhouette's bounding box)."""
    rects, valid = box_to_image_rect(np.asarray(box)[None], camera.K, camera.lidar2cam, camera.width, camera.height)
    assert valid[0], "test box must be visible"
    return rects[0]


def detections(frame_id: str, rows: list[tuple[str, np.ndarray, str, float]]) -> pa.Table:
    """detect2d rows from (camera, rect (4,), class, score) tuples."""
    return pa.Table.from_pylist(
        [{"det_id": f"{frame_id}:{cam}:{k}", "frame_id": frame_id, "camera": cam,
          "x1": float(r[0]), "y1": float(r[1]), "x2": float(r[2]), "y2": float(r[3]),
          "class_name": cls, "score": float(score), "detector": "test", "detector_version": "0"}
         for k, (cam, r, cls, score) in enumerate(rows)],
        schema=DETECTIONS_2D,
    )


def table_boxes(props: pa.Table) -> np.ndarray:
    """(N, 7) boxes of a proposals table."""
    d = props.to_pydict()
    return np.stack([np.asarray(d[c], dtype=np.float64) for c in ("x", "y", "z", "l", "w", "h", "yaw")], axis=1).reshape(-1, 7)
