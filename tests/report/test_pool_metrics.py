"""``report pool``'s paired refinement check: same GT for both boxes, devkit yaw semantics."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from labelfactory.eval.nuscenes import box_errors
from labelfactory.report.pool import heading_flips, paired_refinement
from labelfactory.geometry.boxes import BOX_COLUMNS


def _table(boxes, **cols) -> pa.Table:
    b = np.asarray(boxes, dtype=np.float64)
    return pa.table({**cols, **{c: b[:, i] for i, c in enumerate(BOX_COLUMNS)}})


def test_box_errors_follow_the_devkit_yaw_semantics():
    gt = np.array([[0, 0, 0, 4, 2, 1.5, 0.0]] * 3)
    pred = gt.copy()
    pred[:, 6] = np.pi  # a half turn
    pred[:, 3] = 8.0  # twice as long: aligned IoU 1/2
    e = box_errors(pred, gt, ["truck", "barrier", "traffic_cone"])
    assert e["yaw"][0] == pytest.approx(np.pi) and e["yaw"][1] == pytest.approx(0.0) and np.isnan(e["yaw"][2])
    np.testing.assert_allclose(e["scale"], 0.5)
    np.testing.assert_allclose(e["center"], 0.0)


def test_paired_refinement_scores_both_boxes_against_the_same_gt():
    gt = _table([[10, 0, 0, 7, 2.5, 3, 0.0], [10, 3, 0, 0.4, 0.4, 1, 0.0], [30, 0, 0, 7, 2.5, 3, 0.0]],
                frame_id=["f", "f", "f"], class_name=["truck", "traffic_cone", "truck"], num_points=[50, 5, 0])
    gbs = _table([[10.5, 0, 0, 7, 2.5, 3, np.pi], [10.2, 3, 0, 0.4, 0.4, 1, 1.0], [30, 0, 0, 7, 2.5, 3, 0.0]],
                 proposal_id=["p0", "p1", "p2"])
    local = _table([[10.1, 0, 0, 7, 2.5, 3, 0.0], [10.3, 3, 0, 0.4, 0.4, 1, 2.0], [30, 0, 0, 7, 2.5, 3, 0.0]],
                   frame_id=["f", "f", "f"], class_name=["truck", "traffic_cone", "truck"], parents=[["p0"], ["p1"], ["p2"]])
    out = paired_refinement(gbs, local, gt, ["f"])
    assert out["pairs"] == 2  # the GT without points pairs with nothing
    assert out["center"]["gbs"] == pytest.approx((0.5 + 0.2) / 2) and out["center"]["local"] == pytest.approx((0.1 + 0.3) / 2)
    assert out["yaw"]["pairs"] == 1 and out["yaw"]["gbs"] == pytest.approx(np.pi) and out["yaw"]["local"] == 0.0
    assert out["center"]["improved"] == 0.5
    assert out["per_class"]["traffic_cone"]["yaw"]["gbs"] is None and out["per_class"]["truck"]["pairs"] == 1
    assert paired_refinement(gbs, local, gt, ["other"]) == {"pairs": 0}
    assert out["per_class"]["truck"]["flips"] == {"reversed": 1, "turned_back": 1, "turned_wrong": 0}
    assert out["per_class"]["traffic_cone"]["flips"] is None  # no heading


def test_heading_flips_count_against_brute_force():
    rng = np.random.default_rng(0)
    n = 200
    gt, before, after = (np.zeros((n, 7)) for _ in range(3))
    for b in (gt, before, after):
        b[:, 6] = rng.uniform(-np.pi, np.pi, n)
    classes = list(rng.choice(["car", "truck", "barrier"], n))
    out = heading_flips(before, after, gt, classes)
    assert "barrier" not in out  # half-turn symmetric: no flips to count
    for c in ("car", "truck"):
        rev = turned_back = wrong = 0
        for k in range(n):
            if classes[k] != c:
                continue
            need = abs((gt[k, 6] - before[k, 6] + np.pi) % (2 * np.pi) - np.pi) > np.pi / 2
            turned = abs((after[k, 6] - before[k, 6] + np.pi) % (2 * np.pi) - np.pi) > np.pi / 2
            rev += need
            turned_back += need and turned
            wrong += (not need) and turned
        assert out[c] == {"reversed": rev, "turned_back": turned_back, "turned_wrong": wrong}
        assert 0 < rev < sum(x == c for x in classes)  # the check can fail both ways
