"""Hand-made scenes for the tracking tests: objects on known trajectories seen by an ego that
drives along +x, observed with optional noise, misses and clutter."""

from __future__ import annotations

import numpy as np

from labelfactory.boxes import Boxes, object_array
from labelfactory.geometry.boxes import normalize_yaw
from labelfactory.tracking.scene import SceneFrames
from labelfactory.tracking.world import to_lidar

DT = 0.5


def ego_poses(n: int, speed: float = 5.0, yaw_rate: float = 0.0) -> np.ndarray:
    """(n, 4, 4) lidar -> global poses of an ego at ``speed`` m/s turning at ``yaw_rate`` rad/s."""
    poses = np.zeros((n, 4, 4))
    x = y = yaw = 0.0
    for k in range(n):
        c, s = np.cos(yaw), np.sin(yaw)
        poses[k] = [[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 1.8], [0, 0, 0, 1]]
        x, y, yaw = x + speed * DT * c, y + speed * DT * s, yaw + yaw_rate * DT
    return poses


def scene(poses: np.ndarray, objects: list[dict], rng=None, noise: float = 0.0, yaw_noise: float = 0.0,
          flip_heading: bool = False) -> tuple[SceneFrames, Boxes, dict]:
    """Observations of ``objects`` (each ``{"cls", "size", "track": (F, 3) global x, y, yaw or None
    per frame (None: absent), "score", optional ``seen(k)`` (observed in frame k) and
    ``returns(k)`` (has LiDAR returns in frame k)}``) in the LiDAR frame of each pose; ``flip_heading``
    reverses every observed heading (the GBS failure). Returns the frames, the boxes (fields of
    the labels codec) and the ground truth {row: (object, frame)}. Points: 30 returns inside each
    true box per frame with returns."""
    rng = rng or np.random.default_rng(0)
    n = len(poses)
    rows, truth, pts = [], {}, [[] for _ in range(n)]
    for o, obj in enumerate(objects):
        for k, state in enumerate(obj["track"]):
            if state is None:
                continue
            l, w, h = obj["size"]
            g = np.array([[state[0], state[1], h / 2, l, w, h, state[2]]])
            lb = to_lidar(g, poses[k])[0]
            if obj.get("returns", lambda k: True)(k):
                cube = rng.uniform(-0.4, 0.4, (30, 3)) * [l, w, h]
                c, s = np.cos(lb[6]), np.sin(lb[6])
                pts[k].append(np.c_[lb[0] + c * cube[:, 0] - s * cube[:, 1], lb[1] + s * cube[:, 0] + c * cube[:, 1],
                                    lb[2] + cube[:, 2], np.zeros(30)])
            if obj.get("seen", lambda k: True)(k):
                box = lb.copy()
                box[:2] += rng.normal(0, noise, 2) if noise else 0.0
                box[6] = normalize_yaw(box[6] + (np.pi if flip_heading else 0.0) + (rng.normal(0, yaw_noise) if yaw_noise else 0.0))
                truth[len(rows)] = (o, k)
                rows.append((k, box, obj["cls"], obj.get("score", 0.6)))
    points = [np.concatenate(p).astype(np.float32) if p else np.zeros((1, 4), np.float32) + 500 for p in pts]
    frame_ids = [f"f{k:02d}" for k in range(n)]
    boxes = Boxes(np.array([r[1] for r in rows]).reshape(-1, 7), ids=object_array([f"pool:{i}" for i in range(len(rows))]),
                  frame_ids=object_array([frame_ids[r[0]] for r in rows]), classes=object_array([r[2] for r in rows]),
                  scores=np.array([r[3] for r in rows], dtype=np.float64), sources=object_array(["local"] * len(rows)),
                  parents=object_array([[f"p{i}"] for i in range(len(rows))]), velocity=np.full((len(rows), 2), np.nan))
    frames = SceneFrames(frame_ids, np.arange(n) * DT, poses, lambda k: points[k])
    return frames, boxes, truth


def straight(x0: float, y0: float, vx: float, vy: float, n: int) -> list[tuple[float, float, float]]:
    """(x, y, yaw) per frame of a constant-velocity object heading along its velocity."""
    yaw = float(np.arctan2(vy, vx))
    return [(x0 + vx * DT * k, y0 + vy * DT * k, yaw) for k in range(n)]


def no_gt() -> Boxes:
    return Boxes(np.zeros((0, 7)), frame_ids=object_array([]))
