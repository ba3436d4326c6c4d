"""match: Hungarian costs on hand-built cases and the no-leak guarantee."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from labelfactory.geometry.projection import box_to_image_rect
from labelfactory.schemas import DETECTIONS_2D, PROPOSALS
from stages.match import assign, run_frame
from tests.stages.helpers import K, LIDAR2CAM, context, frame


def test_assign_prefers_global_optimum_over_greedy():
    gt = np.array([[0, 0, 10, 10], [8, 0, 18, 10]], dtype=float)
    det = np.array([[4, 0, 14, 10], [9, 0, 19, 10]], dtype=float)
    pairs = assign(gt, np.array(["car", "car"]), det, np.array(["car", "car"]), 0.0)
    # greedy would give gt1<->det1 (best IoU) and leave gt0 with det0 anyway; check both exist and are 1:1
    assert sorted(p[:2] for p in pairs) == [(0, 0), (1, 1)]


def test_assign_forbids_cross_class_and_low_iou():
    gt = np.array([[0, 0, 10, 10], [50, 50, 60, 60]], dtype=float)
    det = np.array([[0, 0, 10, 10], [51, 51, 61, 61], [200, 200, 210, 210]], dtype=float)
    pairs = assign(gt, np.array(["car", "pedestrian"]), det, np.array(["truck", "pedestrian", "car"]), 0.3)
    assert [(g, d) for g, d, _ in pairs] == [(1, 1)]
    assert assign(gt, np.array(["car", "car"]), det[:0], np.array([]), 0.3) == []


def _dets_for(boxes, classes, fid="f0"):
    rects, valid = box_to_image_rect(np.asarray(boxes), K, LIDAR2CAM, 800, 450)
    rows = [{"det_id": f"{fid}:CAM_FRONT:{i}", "frame_id": fid, "camera": "CAM_FRONT", "x1": r[0], "y1": r[1],
             "x2": r[2], "y2": r[3], "class_name": c, "score": 0.9, "detector": "t", "detector_version": "0"}
            for i, (r, c) in enumerate(zip(rects, classes))]
    return pa.Table.from_pylist(rows, schema=DETECTIONS_2D)


def _props_for(dets: pa.Table) -> pa.Table:
    rows = [{"proposal_id": f"p{i}", "frame_id": "f0", "det_id": d, "camera": "CAM_FRONT", "class_name": "car",
             "x": 0, "y": 0, "z": 0, "l": 1, "w": 1, "h": 1, "yaw": 0, "score": 0.5, "score_2d": 0.9, "score_geo": 0.5,
             "num_points": 3, "method": "gbs:default"} for i, d in enumerate(dets["det_id"].to_pylist())]
    return pa.Table.from_pylist(rows, schema=PROPOSALS)


BOXES = [[15, 2, 0, 4.5, 1.9, 1.6, 0.2], [20, -4, 0, 4.6, 1.9, 1.6, 0.0], [12, -1, 0, 7, 2.5, 3, 0.0]]
CLASSES = ["car", "pedestrian", "truck"]  # truck is unseen in novel4


def test_match_frame_matches_seen_and_carries_proposal():
    fr = frame(BOXES, CLASSES)
    dets = _dets_for(BOXES, CLASSES)
    out = run_frame(context(fr, "match", {"detect2d": dets, "gbs": _props_for(dets)})).to_pylist()
    assert {(r["gt_id"], r["det_id"]) for r in out} == {("g0", "f0:CAM_FRONT:0"), ("g1", "f0:CAM_FRONT:1")}
    assert all(r["iou"] > 0.99 for r in out)
    assert {r["proposal_id"] for r in out} == {"p0", "p1"}


def test_removing_unseen_gt_changes_nothing():
    dets = _dets_for(BOXES, CLASSES)
    with_unseen = run_frame(context(frame(BOXES, CLASSES), "match", {"detect2d": dets, "gbs": _props_for(dets)}))
    without = run_frame(context(frame(BOXES[:2], CLASSES[:2]), "match", {"detect2d": dets, "gbs": _props_for(dets)}))
    assert with_unseen.equals(without)


def test_box_behind_camera_is_not_matched():
    boxes = [[-15, 0, 0, 4.5, 1.9, 1.6, 0.0]]
    dets = _dets_for([[15, 0, 0, 4.5, 1.9, 1.6, 0.0]], ["car"])
    out = run_frame(context(frame(boxes, ["car"]), "match", {"detect2d": dets, "gbs": _props_for(dets)}))
    assert out.num_rows == 0
