"""proposal_report: AP / precision / recall / errors / AR / grouping on hand-built tables."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest

from labelfactory.classes import SPLITS, get_split
from labelfactory.errors import SchemaError
from labelfactory.report.proposals import AR_IOU_THS, proposal_report

from .helpers import as_proposals, boxes_table, empty_proposals, gt_table

FRAMES = ["f0", "f1", "f2"]
NOVEL4 = SPLITS["novel4"]  # unseen: truck, bus, motorcycle, traffic_cone
PRESENT = ("car", "truck", "pedestrian", "bus")


def _shifted(gt: pa.Table, dx: float = 0.0, dy: float = 0.0) -> pa.Table:
    x = gt.column("x").to_numpy() + dx
    y = gt.column("y").to_numpy() + dy
    return as_proposals(gt, x=x, y=y)


def test_perfect_proposals_score_one():
    gt = gt_table()
    r = proposal_report(gt, as_proposals(gt), NOVEL4, frames=FRAMES)
    for name in PRESENT:
        c = r.class_quality(name)
        assert c.num_gt == 6 and c.num_proposals == 6
        assert all(ap == pytest.approx(1.0) for ap in [*c.ap_center.values(), *c.ap_iou.values()])
        assert c.precision == 1.0 and c.recall == 1.0 and c.num_tp == 6
        assert c.trans_err == pytest.approx(0.0) and c.scale_err == pytest.approx(0.0, abs=1e-12)
        assert c.yaw_err == pytest.approx(0.0) and c.size_abs_err == pytest.approx([0.0, 0.0, 0.0])
    for g in ("all", "seen", "unseen"):
        assert r.groups[g].ap == pytest.approx(1.0) and r.groups[g].recall == 1.0
        assert r.groups[g].ar == {"100": pytest.approx(1.0), "1000": pytest.approx(1.0)}
    assert math.isnan(r.class_quality("trailer").ap)  # no GT: excluded, not 0
    assert r.num_gt == 24 and r.num_proposals == 24


def test_shift_of_three_metres_fails_at_two_but_passes_at_four():
    gt = gt_table()
    r = proposal_report(gt, _shifted(gt, dy=3.0), NOVEL4, frames=FRAMES)
    for name in PRESENT:
        c = r.class_quality(name)
        assert c.ap_center["0.5"] == 0.0 and c.ap_center["1"] == 0.0 and c.ap_center["2"] == 0.0
        assert c.ap_center["4"] > 0.0
        assert c.recall == 0.0 and c.precision == 0.0 and math.isnan(c.trans_err)
        assert c.ap_iou["0.25"] == 0.0  # a 3 m sideways shift leaves no IoU > 0.25 for these widths
    assert r.groups["all"].ar["1000"] == 0.0


def test_empty_proposals_give_zeros():
    gt = gt_table()
    r = proposal_report(gt, empty_proposals(), NOVEL4, frames=FRAMES)
    for name in PRESENT:
        c = r.class_quality(name)
        assert c.ap == 0.0 and all(v == 0.0 for v in c.ap_iou.values())
        assert c.recall == 0.0 and c.precision == 0.0 and c.num_proposals == 0
    assert r.groups["unseen"].ar == {"100": 0.0, "1000": 0.0}
    assert r.num_proposals == 0


def test_errors_of_matched_boxes():
    gt = gt_table(classes=("car",), per_class=3)
    yaw = gt.column("yaw").to_numpy() + np.pi  # heading flipped: wrong mod 2 pi, right mod pi
    length = gt.column("l").to_numpy() * 1.1
    props = as_proposals(gt, x=gt.column("x").to_numpy() + 0.5, yaw=yaw, l=length)
    c = proposal_report(gt, props, NOVEL4, frames=FRAMES).class_quality("car")
    assert c.num_tp == 9 and c.trans_err == pytest.approx(0.5)
    assert c.yaw_err == pytest.approx(np.pi) and c.yaw_err_pi == pytest.approx(0.0, abs=1e-9)
    assert c.size_abs_err == pytest.approx([0.45, 0.0, 0.0])
    assert c.scale_err == pytest.approx(1 - 1 / 1.1)


def test_precision_counts_every_proposal():
    gt = gt_table(frames=("f0",), classes=("car",), per_class=4)
    far = boxes_table("f0", [[0.0, 80.0 + 10 * i, 0, 4.5, 1.9, 1.6, 0] for i in range(4)], ["car"] * 4, [0.99] * 4)
    props = pa.concat_tables([as_proposals(gt).drop_columns(["method"]), far])
    c = proposal_report(gt, props, NOVEL4, frames=["f0"]).class_quality("car")
    assert c.precision == pytest.approx(0.5) and c.recall == 1.0
    assert 0.0 < c.ap_center["2"] < 1.0  # false positives ranked first cost precision


def test_ar_counts_only_the_top_k_per_frame():
    # 150 pedestrians on a 3 m grid; 100 high-scoring junk boxes far away outrank the 150 exact
    # proposals, which carry a wrong class: class-agnostic AR still counts them, but only at K = 1000.
    grid = np.array([[5.0 + 3 * i, -20.0 + 3 * j, 0, 0.7, 0.7, 1.8, 0] for i in range(15) for j in range(10)])
    gt = boxes_table("f0", grid, ["pedestrian"] * 150, None, num_points=10)
    junk = np.array([[-60.0 - 3 * i, 0.0, 0, 0.7, 0.7, 1.8, 0] for i in range(100)])
    props = pa.concat_tables([
        boxes_table("f0", junk, ["car"] * 100, np.full(100, 0.9)),
        boxes_table("f0", grid, ["barrier"] * 150, np.full(150, 0.5)),
    ])
    r = proposal_report(gt, props, NOVEL4, frames=["f0"])
    assert r.groups["all"].ar["100"] == 0.0
    assert r.groups["all"].ar["1000"] == pytest.approx(1.0)
    assert r.groups["all"].ar_by_iou["1000"] == pytest.approx([1.0] * len(AR_IOU_THS))
    assert r.class_quality("pedestrian").recall == 0.0  # class-aware: barriers do not match pedestrians


def test_ar_k_is_per_frame():
    gt = pa.concat_tables([gt_table(frames=(f,), classes=("pedestrian",), per_class=6) for f in ("a", "b")])
    junk = [boxes_table(f, [[-70.0 - i, 30.0, 0, 1, 1, 1, 0] for i in range(96)], ["car"] * 96, [0.95] * 96) for f in ("a", "b")]
    props = pa.concat_tables([*junk, as_proposals(gt, score=np.full(gt.num_rows, 0.9, np.float32)).drop_columns(["method"])])
    r = proposal_report(gt, props, NOVEL4, frames=["a", "b"])
    # Per frame: 96 junk + 6 true; the top 100 keep 4 of the 6 true boxes in each frame.
    assert r.groups["all"].ar["100"] == pytest.approx(8 / 12)


def test_seen_unseen_grouping():
    gt = gt_table()
    seen_only = as_proposals(gt).filter(pa.compute.is_in(gt.column("class_name"), pa.array(["car", "pedestrian"])))
    r = proposal_report(gt, seen_only, NOVEL4, frames=FRAMES)
    assert r.groups["seen"].classes == ["car", "pedestrian"] and r.groups["unseen"].classes == ["truck", "bus"]
    assert r.groups["seen"].ap == pytest.approx(1.0) and r.groups["unseen"].ap == 0.0
    assert r.groups["all"].ap == pytest.approx(0.5)
    assert r.groups["seen"].ar["100"] == pytest.approx(1.0) and r.groups["unseen"].ar["100"] == 0.0
    assert r.groups["seen"].num_gt == 12 and r.groups["unseen"].num_gt == 12
    custom = get_split("mine", unseen=["car"])
    r2 = proposal_report(gt, seen_only, custom, frames=FRAMES)
    assert r2.groups["unseen"].classes == ["car"] and r2.groups["unseen"].ap == pytest.approx(1.0)
    assert r2.class_quality("bus").group == "seen"


def test_recall_by_distance_bins():
    boxes = np.array([[5.0, 0, 0, 4.5, 1.9, 1.6, 0], [25.0, 0, 0, 4.5, 1.9, 1.6, 0], [0, 55.0, 0, 4.5, 1.9, 1.6, 0]])
    gt = boxes_table("f0", boxes, ["car", "car", "truck"], None, num_points=5)
    props = boxes_table("f0", boxes[:1], ["car"], [0.5])
    r = proposal_report(gt, props, NOVEL4, frames=["f0"])
    assert r.groups["all"].gt_by_distance == [1, 0, 1, 0, 0, 1]
    rec = r.groups["all"].recall_by_distance
    assert rec[0] == 1.0 and rec[2] == 0.0 and rec[5] == 0.0 and math.isnan(rec[1])
    assert r.groups["unseen"].gt_by_distance == [0, 0, 0, 0, 0, 1]


def test_filters_and_left_out_rows_are_counted():
    boxes = np.array([[10.0, 0, 0, 0.7, 0.7, 1.8, 0], [45.0, 0, 0, 0.7, 0.7, 1.8, 0], [20.0, 0, 0, 0.7, 0.7, 1.8, 0]])
    gt = boxes_table("f0", boxes, ["pedestrian"] * 3, None, num_points=5)
    gt = gt.set_column(gt.schema.get_field_index("num_points"), "num_points", pa.array([5, 5, 0], pa.int32()))
    props = pa.concat_tables([
        boxes_table("f0", boxes, ["pedestrian"] * 3, [0.9, 0.8, 0.7]),
        boxes_table("f0", boxes[:1], ["not_a_class"], [0.6]),
        boxes_table("elsewhere", boxes[:1], ["pedestrian"], [0.6]),
    ])
    r = proposal_report(gt, props, NOVEL4, frames=["f0"], class_range={"pedestrian": 40.0})
    assert r.counts == {"gt_outside_frames": 0, "gt_without_points": 1, "proposals_outside_frames": 1,
                        "proposals_unknown_class": 1, "gt_out_of_range": 1, "proposals_out_of_range": 1}
    c = r.class_quality("pedestrian")
    assert c.num_gt == 1 and c.num_proposals == 2 and c.recall == 1.0 and c.precision == 0.5


def test_missing_columns_raise_schema_error():
    gt = gt_table()
    with pytest.raises(SchemaError, match="score"):
        proposal_report(gt, as_proposals(gt).drop_columns(["score"]), NOVEL4, frames=FRAMES)
    with pytest.raises(SchemaError, match="num_points"):
        proposal_report(gt.drop_columns(["num_points"]), as_proposals(gt), NOVEL4, frames=FRAMES)
