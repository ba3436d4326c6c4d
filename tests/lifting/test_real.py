"""Lifting on the real fixture frames (nuScenes demo keyframe, KITTI): default beats FnP."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from labelfactory.lifting import GBSConfig, lift_frame
from tests.lifting.scene import detections, table_boxes

REAL = Path(__file__).resolve().parents[1] / "fixtures" / "real"
NUSCENES = REAL / "nuscenes_demo"
KITTI = REAL / "kitti"


def recall(frame, props: pa.Table, threshold: float = 2.0) -> float:
    """Greedy class-aware BEV-centre matching (nuScenes style): share of GT boxes matched."""
    boxes, classes = table_boxes(props), np.asarray(props.column("class_name").to_pylist(), dtype=object)
    taken = np.zeros(len(frame.gt), dtype=bool)
    for i in np.argsort(-np.asarray(props.column("score").to_pylist()), kind="stable"):
        d = np.hypot(frame.gt.boxes[:, 0] - boxes[i, 0], frame.gt.boxes[:, 1] - boxes[i, 1])
        d[(frame.gt.classes != classes[i]) | taken] = np.inf
        j = int(np.argmin(d))
        taken[j] |= bool(d[j] < threshold)
    return float(taken.mean())


def _frames(kind: str, root: Path):
    if not root.is_dir():
        pytest.skip(f"real fixture {root} is absent (copied by the data fixtures; see tests/fixtures/real/NOTICE.md)")
    from labelfactory.data.adapters import DatasetConfig, make_adapter

    adapter = make_adapter(DatasetConfig(kind=kind, root=str(root)))
    for fid in adapter.list_frames():
        rows = [(a["camera"], np.array([a["x1"], a["y1"], a["x2"], a["y2"]]), a["class_name"], 1.0)
                for a in adapter.annotations_2d(fid)]
        yield adapter.load(fid), detections(fid, rows)


def _recalls(kind: str, root: Path) -> dict[str, float]:
    hits = {"fnp": [], "default": []}
    for frame, dets in _frames(kind, root):
        for preset in hits:
            cfg = GBSConfig(preset=preset, nms_2d_iou=1.0)
            props = lift_frame(frame.points(), frame.cameras, dets, cfg, lidar2ego=frame.lidar2ego)
            hits[preset].append((recall(frame, props), len(frame.gt)))
    return {k: sum(r * n for r, n in v) / sum(n for _, n in v) for k, v in hits.items()}


def test_default_beats_fnp_on_the_nuscenes_frame():
    r = _recalls("nuscenes-info", NUSCENES)
    assert r["default"] > r["fnp"], r
    assert r["default"] > 0.5, r  # OV-SCAN's PSO reaches 0.50 on this frame


def test_default_at_least_matches_fnp_on_kitti():
    r = _recalls("kitti", KITTI)
    assert r["default"] >= r["fnp"], r
