"""Hand-built frames and contexts for stage unit tests."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from labelfactory.config import load_config
from labelfactory.data.frame import Camera, Frame, GTBoxes
from labelfactory.runtime.stage import FrameContext

# A forward camera: OpenCV frame from a lidar frame with x forward, y left, z up.
LIDAR2CAM = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
K = np.array([[500.0, 0, 400], [0, 500.0, 225], [0, 0, 1]])


def camera(name="CAM_FRONT") -> Camera:
    return Camera(name, "/nonexistent.jpg", K, LIDAR2CAM, 800, 450)


def frame(boxes, classes, ids=None, frame_id="f0") -> Frame:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    ids = ids or [f"g{i}" for i in range(len(boxes))]
    gt = GTBoxes(boxes, np.array(classes, dtype=object), np.full(len(boxes), 50), np.array(ids, dtype=object))
    return Frame(frame_id, "s0", 0, "/nonexistent.bin", "kitti_bin", (camera(),), gt)


def context(fr: Frame, stage: str, inputs: dict[str, pa.Table], *overrides: str) -> FrameContext:
    cfg = load_config(None, list(overrides))
    return FrameContext(fr.frame_id, fr, getattr(cfg, stage), cfg, inputs, {})
