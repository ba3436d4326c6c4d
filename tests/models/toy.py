"""Toy scenes for model tests: a 6-camera rig, boxes, LiDAR points on the boxes and painted images.

Everything is in memory (no files): samples are built with ``make_sample(..., images=, points=)``.
"""

from __future__ import annotations

import numpy as np

from labelfactory.classes import CLASS_INDEX
from labelfactory.data.frame import Camera, Frame
from labelfactory.geometry.projection import box_to_image_rect
from labelfactory.models import InputSpec, TrainConfig, build_model, collate, make_local_queries, make_sample, train

GROUND_Z = -1.8
CLASS_COLOURS = {
    name: np.array([(37 * i) % 255, (91 * i + 60) % 255, (151 * i + 120) % 255], np.uint8) for name, i in CLASS_INDEX.items()
}


def look_at_lidar2cam(yaw: float, position=(0.0, 0.0, 0.0)) -> np.ndarray:
    """lidar2cam of a camera at ``position`` looking horizontally along heading ``yaw`` (OpenCV frame)."""
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    R = np.stack([right, down, fwd])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(position, dtype=np.float64)
    return T


def camera_rig(count: int = 6, width: int = 128, height: int = 64, hfov_deg: float = 70.0) -> tuple[Camera, ...]:
    fx = width / 2 / np.tan(np.radians(hfov_deg) / 2)
    K = np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1.0]])
    return tuple(
        Camera(f"CAM_{i}", f"<memory>/cam{i}.png", K, look_at_lidar2cam(2 * np.pi * i / count), width, height)
        for i in range(count)
    )


def toy_frame(frame_id: str = "toy-0", cameras: tuple[Camera, ...] | None = None) -> Frame:
    return Frame(frame_id, "scene-toy", 0, "<memory>/lidar.bin", "nuscenes_bin", camera_rig() if cameras is None else cameras)


def toy_boxes(rng: np.random.Generator, n: int = 4, extent: float = 10.0, classes=("car", "pedestrian", "truck", "barrier")):
    """``n`` non-overlapping boxes on the ground within ±extent m; returns boxes (n, 7), class names."""
    sizes = {"car": (4.5, 1.9, 1.6), "pedestrian": (0.7, 0.7, 1.75), "truck": (7.0, 2.5, 3.0), "barrier": (0.6, 2.0, 1.0),
             "bus": (10.0, 2.8, 3.3), "traffic_cone": (0.4, 0.4, 0.8)}
    boxes, names = [], []
    while len(boxes) < n:
        name = classes[len(boxes) % len(classes)]
        l, w, h = sizes[name]
        x, y = rng.uniform(-extent, extent, 2)
        if np.hypot(x, y) < 3.0 or any(np.hypot(x - b[0], y - b[1]) < 5.0 for b in boxes):
            continue
        boxes.append([x, y, GROUND_Z + h / 2, l, w, h, rng.uniform(-np.pi, np.pi)])
        names.append(name)
    return np.asarray(boxes), names


def toy_points(
    rng: np.random.Generator, boxes: np.ndarray, per_box: int = 300, ground: int = 1500, extent: float = 12.8
) -> np.ndarray:
    """nuScenes-format points (P, 5): inside every box (intensity 200) plus ground (intensity 20)."""
    flat = rng.uniform(-extent, extent, (ground, 2))
    pts = [np.c_[flat, np.full(ground, GROUND_Z), np.full(ground, 20.0), np.zeros(ground)]]
    for b in boxes:
        local = rng.uniform(-0.5, 0.5, (per_box, 3)) * b[3:6]
        c, s = np.cos(b[6]), np.sin(b[6])
        xyz = np.c_[c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]] + b[:3]
        pts.append(np.c_[xyz, np.full(per_box, 200.0), np.zeros(per_box)])
    return np.concatenate(pts).astype(np.float32)


def toy_images(frame: Frame, boxes: np.ndarray, names: list[str]) -> list[np.ndarray]:
    """RGB images with each box's projected rectangle painted in its class colour (far boxes first)."""
    images = []
    order = np.argsort(-np.hypot(boxes[:, 0], boxes[:, 1])) if len(boxes) else np.zeros(0, int)
    for cam in frame.cameras:
        img = np.full((cam.height, cam.width, 3), 90, np.uint8)
        img[cam.height // 2 :] = 60
        rects, valid = box_to_image_rect(boxes, cam.K, cam.lidar2cam, cam.width, cam.height)
        for k in order:
            if valid[k]:
                x1, y1, x2, y2 = rects[k].astype(int)
                img[y1 : max(y2, y1 + 1), x1 : max(x2, x1 + 1)] = CLASS_COLOURS[names[k]]
        images.append(img)
    return images


def toy_scene(seed: int = 0, n: int = 4, frame_id: str = "toy-0", **kw):
    """(frame, boxes, names, images, points) of one toy frame."""
    rng = np.random.default_rng(seed)
    frame = toy_frame(frame_id)
    boxes, names = toy_boxes(rng, n, **kw)
    return frame, boxes, names, toy_images(frame, boxes, names), toy_points(rng, boxes)


def overfit(cfg, frame_sample, steps: int, lr: float):
    """A model of ``cfg`` (seed 0) trained on the one-frame batch of ``frame_sample`` (5 warm-up
    steps): (model, batch, [per-step loss parts])."""
    model = build_model(cfg, 0)
    batch = collate([frame_sample])
    return model, batch, train(model, [batch], TrainConfig(steps=steps, lr=lr, warmup_steps=5)).history


def toy_teacher_batch(cfg):
    """Two toy frames for the teacher: GT + 0.2 m as local queries, matched to their GT except the
    trucks' (no target: the unseen-class rule)."""
    samples = []
    for seed in (0, 1):
        frame, boxes, names, images, points = toy_scene(seed, frame_id=f"f{seed}", n=4)
        targets = np.where(np.array([n == "truck" for n in names])[:, None], np.nan, boxes)
        local = make_local_queries(boxes + 0.2, names, targets, [None if n == "truck" else n for n in names])
        samples.append(make_sample(frame, InputSpec.for_teacher(cfg), boxes, names, local=local, images=images, points=points))
    return collate(samples)


def toy_moving_scene(seed: int = 0, n: int = 4, frame_id: str = "toy-0", sweeps: int = 10, dt: float = 0.05,
                     max_speed: float = 6.0):
    """A multi-sweep toy frame of boxes moving at constant velocity: (frame, boxes, names, velocity
    (n, 2) m/s, points (P, 5), lag (P,) s). Sweep ``k`` (lag ``k * dt`` seconds) sees every box where it
    was then, ``centre - velocity * lag``, and ground of its own; the boxes are where they are at lag 0."""
    rng = np.random.default_rng(seed)
    boxes, names = toy_boxes(rng, n, extent=8.0)
    velocity = rng.uniform(-max_speed, max_speed, (n, 2))
    points, lag = [], []
    for k in range(sweeps):
        past = boxes.copy()
        past[:, :2] -= velocity * k * dt
        pts = toy_points(rng, past, per_box=60, ground=200)
        points.append(pts)
        lag.append(np.full(pts.shape[0], k * dt))
    return toy_frame(frame_id), boxes, names, velocity, np.concatenate(points), np.concatenate(lag)
