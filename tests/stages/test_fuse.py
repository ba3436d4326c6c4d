"""fuse: source weights, the score floor, seen-GT overlap removal and the NMS mode, through the
stage's own ``run_frame`` and config (novel4: truck and traffic_cone unseen, car seen)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from labelfactory.geometry.iou import bev_iou
from labelfactory.schemas import LABELS, PROPOSALS
from stages.fuse import STAGE
from tests.stages.helpers import context, frame

TRUCK = [20.0, 5.0, 0.0, 7.0, 2.5, 3.0, 0.0]


def _gbs(*rows: tuple[str, str, list[float], float]) -> pa.Table:
    """gbs rows from (proposal id, class, box, score)."""
    return pa.Table.from_pylist([
        {"proposal_id": pid, "frame_id": "f0", "det_id": f"d:{pid}", "camera": "CAM_FRONT", "class_name": cls,
         **dict(zip("xyzlwh", box[:6])), "yaw": box[6], "score": score, "score_2d": score, "score_geo": 0.5,
         "num_points": 10, "method": "gbs:default"} for pid, cls, box, score in rows], schema=PROPOSALS)


def _refine(*rows: tuple[str, str, str, list[float], float]) -> pa.Table:
    """refine rows from (label id, source, class, box, score)."""
    return pa.Table.from_pylist([
        {"label_id": lid, "frame_id": "f0", "class_name": cls, **dict(zip("xyzlwh", box[:6])), "yaw": box[6],
         "score": score, "source": src, "vx": None, "vy": None, "parents": [lid.split(":")[-1]] if src == "local" else []}
        for lid, src, cls, box, score in rows], schema=LABELS)


ALL_SOURCES = 'fuse.sources=["gbs", "local", "global"]'


def _fuse(gbs: pa.Table, refine: pa.Table, *overrides: str, gt=((), ())) -> list[dict]:
    """The fused rows of one frame; every source enters unless ``overrides`` set ``fuse.sources``."""
    fr = frame(list(gt[0]), list(gt[1]))
    if not any(o.startswith("fuse.sources=") for o in overrides):
        overrides = (ALL_SOURCES, *overrides)
    rows = STAGE.run_frame(context(fr, "fuse", {"gbs": gbs, "refine": refine}, *overrides)).to_pylist()
    return sorted(rows, key=lambda r: r["label_id"])


def _pseudo(rows: list[dict]) -> list[tuple[str, str]]:
    return [(r["label_id"], r["source"]) for r in rows if r["source"] != "gt"]


def _shifted(box: list[float], dx: float = 0.0, dz: float = 0.0) -> list[float]:
    return [box[0] + dx, box[1], box[2] + dz, *box[3:]]


def test_source_weights_decide_which_overlapping_box_survives():
    gbs = _gbs(("p0", "truck", TRUCK, 0.9))
    refine = _refine(("local:p0", "local", "truck", _shifted(TRUCK, 0.2), 0.8))
    # default weights: gbs 0.9 x 0.85 = 0.765 < local 0.8 x 1.0 -> the rectified box wins
    rows = _fuse(gbs, refine)
    assert _pseudo(rows) == [("pool:local:p0", "local")]
    assert rows[0]["score"] == pytest.approx(0.8, abs=1e-6)  # the original score, not the weighted one
    assert rows[0]["parents"] == ["p0"]
    # equal weights: the higher raw score (the GBS box) wins
    rows = _fuse(gbs, refine, "fuse.source_weights={gbs = 1.0, local = 1.0, global = 0.95}")
    assert _pseudo(rows) == [("pool:p0", "gbs")]
    assert rows[0]["parents"] == ["p0"] and rows[0]["score"] == pytest.approx(0.9, abs=1e-6)


def test_sources_select_which_proposal_sets_enter_the_pool():
    gbs = _gbs(("p0", "truck", TRUCK, 0.9))
    refine = _refine(("global:f0:0", "global", "traffic_cone", [8.0, -3.0, 0.0, 0.4, 0.4, 1.0, 0.0], 0.5))
    assert _pseudo(_fuse(gbs, refine)) == [("pool:global:f0:0", "global"), ("pool:p0", "gbs")]
    assert _pseudo(_fuse(gbs, refine, 'fuse.sources=["local", "global"]')) == [("pool:global:f0:0", "global")]
    assert _pseudo(_fuse(gbs, refine, 'fuse.sources=["gbs"]')) == [("pool:p0", "gbs")]


def test_the_default_sources_are_the_rectified_ones():
    from stages.fuse import FuseConfig

    assert FuseConfig().sources == ["local", "global"]
    gbs = _gbs(("p0", "truck", TRUCK, 0.9))
    refine = _refine(("local:f0:p0", "local", "truck", TRUCK, 0.8))
    fr = frame([], [])
    rows = STAGE.run_frame(context(fr, "fuse", {"gbs": gbs, "refine": refine})).to_pylist()
    assert _pseudo(rows) == [("pool:local:f0:p0", "local")]


def test_min_score_applies_to_the_weighted_score():
    gbs = _gbs(("p0", "truck", TRUCK, 0.1))  # weighted: 0.1 x 0.85 = 0.085
    assert _pseudo(_fuse(gbs, _refine(), "fuse.min_score=0.08")) == [("pool:p0", "gbs")]
    assert _pseudo(_fuse(gbs, _refine(), "fuse.min_score=0.09")) == []


def test_seen_class_proposals_never_enter_the_pool():
    gbs = _gbs(("p0", "car", TRUCK, 0.9))
    refine = _refine(("local:p0", "local", "car", TRUCK, 0.9))
    assert _pseudo(_fuse(gbs, refine)) == []


def test_pseudo_labels_overlapping_seen_gt_are_dropped():
    car = _shifted(TRUCK, 3.0)
    iou = float(bev_iou(np.array([TRUCK]), np.array([car]))[0, 0])
    assert 0.1 < iou < 0.9
    gbs = _gbs(("p0", "truck", TRUCK, 0.9))
    gt = ([car, [40.0, -8.0, 0.0, 7.0, 2.5, 3.0, 0.0]], ["car", "truck"])
    kept = _fuse(gbs, _refine(), f"fuse.seen_gt_overlap={iou + 0.01:.4f}", gt=gt)
    dropped = _fuse(gbs, _refine(), f"fuse.seen_gt_overlap={iou - 0.01:.4f}", gt=gt)
    assert _pseudo(kept) == [("pool:p0", "gbs")] and _pseudo(dropped) == []
    for rows in (kept, dropped):  # seen GT is in the pool with score 1; unseen GT never is
        gt_rows = [r for r in rows if r["source"] == "gt"]
        assert [(r["label_id"], r["class_name"], r["score"], r["parents"]) for r in gt_rows] == [("gt:g0", "car", 1.0, ["g0"])]


def test_nms_threshold_and_mode():
    gbs = _gbs(("p0", "truck", TRUCK, 0.9), ("p1", "truck", _shifted(TRUCK, 1.0), 0.8))
    iou = float(bev_iou(np.array([TRUCK]), np.array([_shifted(TRUCK, 1.0)]))[0, 0])
    assert _pseudo(_fuse(gbs, _refine(), f"fuse.nms_iou={iou - 0.05:.4f}")) == [("pool:p0", "gbs")]
    assert _pseudo(_fuse(gbs, _refine(), f"fuse.nms_iou={iou + 0.05:.4f}")) == [("pool:p0", "gbs"), ("pool:p1", "gbs")]
    # the same footprint one box height higher: suppressed in BEV, kept in 3D (no volume overlap)
    stacked = _gbs(("p0", "truck", TRUCK, 0.9), ("p1", "truck", _shifted(TRUCK, dz=TRUCK[5]), 0.8))
    assert _pseudo(_fuse(stacked, _refine())) == [("pool:p0", "gbs")]
    assert _pseudo(_fuse(stacked, _refine(), 'fuse.nms_mode="3d"')) == [("pool:p0", "gbs"), ("pool:p1", "gbs")]
    with pytest.raises(Exception, match="nms_mode"):
        _fuse(stacked, _refine(), 'fuse.nms_mode="2d"')
