"""Hand-built frames, configs and contexts for the detect2d tests."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow as pa

from labelfactory.config import ClassesSection
from labelfactory.data.adapters import DatasetConfig
from labelfactory.data.frame import Camera, Frame, GTBoxes
from labelfactory.runtime.stage import FrameContext
from labelfactory.stages.detect2d import Detect2DConfig, run_frame, setup

#: OpenCV camera frame from a lidar frame with x forward, y left, z up: the camera looks along +x.
FORWARD = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


def yaw_camera(yaw: float) -> np.ndarray:
    """lidar2cam of a camera at the lidar origin looking along heading ``yaw`` (about +z)."""
    c, s = np.cos(yaw), np.sin(yaw)
    world_to_heading = np.array([[c, s, 0, 0], [-s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    return FORWARD @ world_to_heading


def intrinsics(width: int, height: int, focal: float) -> np.ndarray:
    return np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])


def camera(name: str = "CAM_FRONT", yaw: float = 0.0, width: int = 800, height: int = 450, focal: float = 500.0,
           image_path: str = "/nonexistent.jpg") -> Camera:
    return Camera(name, image_path, intrinsics(width, height, focal), yaw_camera(yaw), width, height)


def frame(boxes=(), classes=(), cameras: tuple[Camera, ...] | None = None, frame_id: str = "f0") -> Frame:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    gt = GTBoxes(boxes, np.array(list(classes), dtype=object), np.full(len(boxes), 50),
                 np.array([f"{frame_id}:{i}" for i in range(len(boxes))], dtype=object))
    return Frame(frame_id, "s0", 0, "/nonexistent.bin", "kitti_bin", cameras or (camera(),), gt)


def run_config(split: str = "novel4", seen=None, unseen=None, dataset: DatasetConfig | None = None):
    """The two global sections detect2d reads: ``classes`` and ``dataset``."""
    return SimpleNamespace(classes=ClassesSection(split=split, seen=seen, unseen=unseen),
                           dataset=dataset or DatasetConfig())


def detect(fr: Frame, cfg: Detect2DConfig, config=None, state=None) -> pa.Table:
    """Run the stage on one frame exactly like the runtime: setup once, then run_frame."""
    config = config or run_config()
    state = state if state is not None else setup(cfg, config, {})
    return run_frame(FrameContext(fr.frame_id, fr, cfg, config, {"ingest": pa.table({})}, {}, state))


def write_images(root: Path, names: list[str], width: int, height: int, seed: int = 0) -> list[str]:
    """Random RGB PNGs ``root/<name>.png``; returns their paths."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    paths = []
    for name in names:
        path = root / f"{name}.png"
        Image.fromarray(rng.integers(0, 255, (height, width, 3), dtype=np.uint8)).save(path)
        paths.append(str(path))
    return paths


def rect_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of (N, 4) and (M, 4) x1y1x2y2 rectangles -> (N, M)."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda r: (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter)


def boxes_of(table: pa.Table) -> np.ndarray:
    return np.stack([table.column(c).to_numpy() for c in ("x1", "y1", "x2", "y2")], axis=1).astype(np.float64)


def assert_valid_detections(table: pa.Table, fr: Frame, classes=None) -> None:
    """Schema, id format and uniqueness, boxes inside their image, classes, scores."""
    from labelfactory.schemas import DETECTIONS_2D

    assert table.schema.equals(DETECTIONS_2D, check_metadata=False)
    ids = table.column("det_id").to_pylist()
    assert len(set(ids)) == len(ids)
    sizes = {c.name: (c.width, c.height) for c in fr.cameras}
    boxes = boxes_of(table)
    for det_id, f, cam, (x1, y1, x2, y2), cls, score in zip(
        ids, table.column("frame_id").to_pylist(), table.column("camera").to_pylist(), boxes,
        table.column("class_name").to_pylist(), table.column("score").to_pylist(),
    ):
        assert f == fr.frame_id and det_id.startswith(f"{fr.frame_id}:{cam}:")
        w, h = sizes[cam]
        assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h
        assert 0.0 <= score <= 1.0
        if classes is not None:
            assert cls in classes
    for cam in sizes:  # per camera ids are 0..n-1
        ks = sorted(int(i.rsplit(":", 1)[1]) for i, c in zip(ids, table.column("camera").to_pylist()) if c == cam)
        assert ks == list(range(len(ks)))


def max_same_group_iou(table: pa.Table) -> float:
    """Largest IoU between two detections of the same camera and class (0 when none)."""
    boxes = boxes_of(table)
    keys = list(zip(table.column("camera").to_pylist(), table.column("class_name").to_pylist()))
    worst = 0.0
    for key in set(keys):
        idx = [i for i, k in enumerate(keys) if k == key]
        if len(idx) > 1:
            iou = rect_iou(boxes[idx], boxes[idx])
            np.fill_diagonal(iou, 0.0)
            worst = max(worst, float(iou.max()))
    return worst
