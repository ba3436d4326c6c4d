"""A frame with thousands of 2D detections: GBS searches them in bounded chunks, so its memory
grows only with what it keeps per detection (before: the whole frame in one batch and an N x N
pair matrix for the camera merge, 0.17 MB per detection: 20,000 boxes took 3.8 GB), and the
chunked result is the one-batch result bit for bit."""

from __future__ import annotations

import importlib.util
import tracemalloc

import numpy as np
import pytest

from labelfactory.lifting import GBSConfig, lift_frame
from labelfactory.lifting import lift, merge
from tests.conftest import REPO
from tests.tables import tables_equal

_spec = importlib.util.spec_from_file_location("gbs_memory", REPO / "bench" / "gbs_memory.py")
gbs_memory = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gbs_memory)


def _lift(n: int, preset: str = "default"):
    frame, points, dets = gbs_memory._detections(n)
    return lift_frame(points, frame.cameras, dets, GBSConfig(preset=preset, nms_2d_iou=1.0), lidar2ego=frame.lidar2ego)


@pytest.mark.parametrize("preset", ["default", "fnp"])
def test_chunked_search_and_merge_equal_one_batch(preset, monkeypatch):
    """600 detections on the real demo frame: search chunks of 50 and merge blocks of 37 rows give
    the table of one batch and one full pair matrix."""
    monkeypatch.setattr(lift, "CHUNK_DETECTIONS", 10**6)
    monkeypatch.setattr(merge, "BLOCK", 10**6)
    whole = _lift(600, preset)
    monkeypatch.setattr(lift, "CHUNK_DETECTIONS", 50)
    monkeypatch.setattr(merge, "BLOCK", 37)
    chunked = _lift(600, preset)
    assert whole.num_rows > 400 and tables_equal(chunked, whole)


def _dense_groups(boxes, classes, cameras, iou, distance):
    """The merge over every pair of the full N x N matrix (the reference of the blockwise one)."""
    from labelfactory.geometry.iou import bev_iou_paired

    rows, cols = np.nonzero(np.triu((classes[:, None] == classes[None, :]) & (cameras[:, None] != cameras[None, :]), 1))
    centre = np.hypot(boxes[rows, 0] - boxes[cols, 0], boxes[rows, 1] - boxes[cols, 1])
    link = (centre < distance) | (bev_iou_paired(boxes[rows], boxes[cols]) > iou)
    return rows[link], cols[link]


@pytest.mark.parametrize("seed", range(3))
def test_the_blockwise_pairs_hold_every_linkable_pair(seed, monkeypatch):
    rng = np.random.default_rng(seed)
    n = 300
    boxes = np.column_stack([rng.uniform(-30, 30, (n, 2)), np.zeros(n), rng.uniform(0.3, 6.0, (n, 3)),
                             rng.uniform(-np.pi, np.pi, n)])
    classes = rng.choice(np.array(["car", "pedestrian", "barrier"], dtype=object), n)
    cameras = rng.choice(np.array(["CAM_FRONT", "CAM_BACK", "CAM_FRONT_LEFT"], dtype=object), n)
    monkeypatch.setattr(merge, "BLOCK", 41)
    rows, cols = merge._candidate_pairs(boxes, classes, cameras, 1.0)
    ref_rows, ref_cols = _dense_groups(boxes, classes, cameras, 0.1, 1.0)
    kept = set(zip(rows.tolist(), cols.tolist()))
    assert set(zip(ref_rows.tolist(), ref_cols.tolist())) <= kept
    assert list(zip(rows.tolist(), cols.tolist())) == sorted(kept)  # row-major, as np.nonzero gives
    groups = merge.merge_groups(boxes, classes, cameras, 0.1, 1.0)
    monkeypatch.setattr(merge, "BLOCK", 10**6)
    assert [g.tolist() for g in groups] == [g.tolist() for g in merge.merge_groups(boxes, classes, cameras, 0.1, 1.0)]


def _peak_mib(n: int) -> float:
    frame, points, dets = gbs_memory._detections(n)
    cfg = GBSConfig(nms_2d_iou=1.0)
    tracemalloc.start()
    try:
        lift_frame(points, frame.cameras, dets, cfg, lidar2ego=frame.lidar2ego)
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def test_peak_memory_grows_far_slower_than_the_box_count():
    """4x the detections: under 1.8x the peak (one batch: 3.3x, 12 -> 40 MiB)."""
    small, large = _peak_mib(300), _peak_mib(1200)
    assert large < 1.8 * small, (small, large)
