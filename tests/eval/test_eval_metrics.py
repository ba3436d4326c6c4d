"""EvalBoxes validation, filtering, DetectionMetrics summaries (seen/unseen) and tables."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labelfactory.classes import CLASSES, SPLITS, get_split
from labelfactory.errors import ConfigError, DataError, UnknownClassError
from labelfactory.eval import (
    DetectionConfig,
    EvalBoxes,
    MetricData,
    calc_ap,
    calc_tp,
    comparison_table,
    evaluate,
    filter_eval_boxes,
    per_class_table,
    summary_table,
    with_ego_translation,
)


def scene(rng: np.random.Generator, n_samples: int = 6, per_sample: int = 12, noise: float = 0.3):
    """GT of every class around the ego vehicle plus noisy detections of most of them."""
    rows = []
    for s in range(n_samples):
        for _ in range(per_sample):
            c = CLASSES[rng.integers(len(CLASSES))]
            rows.append((f"s{s}", c, *rng.uniform(-25, 25, 2), *rng.uniform(0.5, 4, 3), rng.uniform(-3, 3)))
    sample = [r[0] for r in rows]
    name = [r[1] for r in rows]
    b = np.array([r[2:] for r in rows])
    boxes = np.c_[b[:, :2], np.zeros(len(rows)), b[:, 2:]]
    gt = EvalBoxes.from_boxes(sample, name, boxes, velocity=rng.normal(size=(len(rows), 2)),
                              num_pts=np.full(len(rows), 10), attribute=[""] * len(rows), source="gt")
    keep = rng.random(len(rows)) < 0.8
    det = boxes[keep].copy()
    det[:, :2] += rng.normal(0, noise, (keep.sum(), 2))
    pred = EvalBoxes.from_boxes(np.array(sample)[keep], np.array(name)[keep], det, score=rng.random(keep.sum()),
                                velocity=rng.normal(size=(keep.sum(), 2)), source="pred")
    return gt, pred


# ------------------------------------------------------------------ EvalBoxes
def test_from_boxes_uses_devkit_size_order_and_round_trips():
    boxes = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.3]])  # l=4 along heading, w=2
    eb = EvalBoxes.from_boxes(["s"], ["car"], boxes)
    assert eb.size.tolist() == [[2.0, 4.0, 1.5]]  # (w, l, h)
    np.testing.assert_array_equal(eb.to_boxes(), boxes)
    back = EvalBoxes.from_records(eb.to_records())
    np.testing.assert_allclose(back.to_boxes(), boxes, atol=1e-12)
    assert np.isnan(back.velocity).all() and back.score.tolist() == [-1.0] and back.num_pts.tolist() == [-1]


@pytest.mark.parametrize(
    "change, error, message",
    [
        ({"name": ["plane"]}, UnknownClassError, "unknown detection class"),
        ({"size": [[0.0, 1.0, 1.0]]}, DataError, "size"),
        ({"translation": [[np.nan, 0.0, 0.0]]}, DataError, "translation must be finite"),
        ({"score": [np.nan]}, DataError, "score must be finite"),
        ({"velocity": [[np.inf, 0.0]]}, DataError, "velocity"),
        ({"attribute": ["vehicle.flying"]}, DataError, "unknown attribute"),
        ({"yaw": [0.0, 1.0]}, DataError, "rows"),
    ],
)
def test_bad_boxes_raise_named_errors(change, error, message):
    cols = dict(sample=["s"], name=["car"], translation=[[0.0, 0.0, 0.0]], size=[[1.0, 1.0, 1.0]], yaw=[0.0])
    with pytest.raises(error, match=message) as info:
        EvalBoxes(**{**cols, **change}, source="my_preds.parquet")
    assert "my_preds.parquet" in str(info.value) and "fix:" in str(info.value)


# ------------------------------------------------------------------ filtering
def test_filter_class_range_points_and_bike_racks():
    names = ["car", "car", "barrier", "bicycle", "bicycle", "pedestrian"]
    xy = [(49.9, 0), (50.0, 0), (29.0, 8.0), (10, 10), (20, 20), (5, 5)]
    boxes = np.array([[x, y, 0.5, 1.0, 1.0, 1.0, 0.0] for x, y in xy])
    gt = EvalBoxes.from_boxes(["s"] * 6, names, boxes, num_pts=[5, 5, 5, 5, 5, 0])
    rack = {"s": np.array([[10.2, 10.0, 0.5, 3.0, 1.0, 1.5, 0.0]])}
    kept = filter_eval_boxes(gt, bike_racks=rack)
    # 50.0 is not < 50; barrier at 30.08 m > 30; first bicycle inside the rack; pedestrian has 0 points
    assert kept.translation[:, 0].tolist() == [49.9, 20.0]
    assert len(filter_eval_boxes(gt)) == 3  # without racks the first bicycle stays


def test_with_ego_translation_and_missing_pose():
    gt = EvalBoxes.from_boxes(["a", "b"], ["car", "car"], np.array([[100.0, 0, 0, 4, 2, 1.5, 0]] * 2))
    moved = with_ego_translation(gt, {"a": [60.0, 0, 0], "b": [100.0, 45.0, 0]})
    assert moved.ego_translation[:, :2].tolist() == [[40.0, 0.0], [0.0, -45.0]]
    assert len(filter_eval_boxes(moved)) == 2
    with pytest.raises(DataError, match="no ego position"):
        with_ego_translation(gt, {"a": [0, 0, 0]})


# ------------------------------------------------------------------ metrics
def test_perfect_detections_score_one():
    gt, _ = scene(np.random.default_rng(1), noise=0.0)
    pred = EvalBoxes.from_boxes(gt.sample, gt.name, gt.to_boxes(), score=np.linspace(1, 0.5, len(gt)),
                                velocity=gt.velocity, attribute=gt.attribute)
    m = evaluate(gt, pred)
    assert m.mean_ap == pytest.approx(1.0)
    for k in ("trans_err", "scale_err", "orient_err", "vel_err"):
        assert m.tp_errors[k] == pytest.approx(0.0, abs=1e-12)
    # every GT attribute is '': all attribute errors NaN -> the devkit's cummean makes them 1
    assert m.tp_errors["attr_err"] == 1.0 and m.tp_scores["attr_err"] == 0.0
    assert m.nd_score == pytest.approx((5 * 1.0 + 4) / 10)


def test_seen_unseen_ap_and_class_subsets():
    gt, pred = scene(np.random.default_rng(2))
    m = evaluate(gt, pred)
    split = SPLITS["novel4"]
    aps = m.mean_dist_aps
    assert m.ap_seen(split) == pytest.approx(np.mean([aps[c] for c in split.seen]))
    assert m.ap_unseen(split) == pytest.approx(np.mean([aps[c] for c in split.unseen]))
    assert 0.0 < m.ap_unseen(split) < 1.0
    custom = get_split("mine", unseen=["car"])
    assert m.ap_unseen(custom) == pytest.approx(aps["car"])
    sub = evaluate(gt, pred, classes=["car", "bus"])
    assert sub.mean_ap == pytest.approx((aps["car"] + aps["bus"]) / 2)
    with pytest.raises(DataError, match="not evaluated"):
        sub.ap_over(["truck"])


def test_excluded_tp_metrics_are_nan_and_class_without_gt_scores_zero():
    gt, pred = scene(np.random.default_rng(3))
    gt = gt.select(gt.name != "trailer")
    m = evaluate(gt, pred)
    assert math.isnan(m.label_tp_errors["traffic_cone"]["orient_err"])
    assert math.isnan(m.label_tp_errors["barrier"]["vel_err"]) and not math.isnan(m.label_tp_errors["barrier"]["orient_err"])
    assert m.mean_dist_aps["trailer"] == 0.0 and m.label_tp_errors["trailer"]["trans_err"] == 1.0


def test_calc_ap_and_calc_tp_edges():
    md = MetricData.no_predictions()
    assert calc_ap(md) == 0.0 and calc_tp(md, 0.1, "trans_err") == 1.0 and md.max_recall_ind == 0
    with pytest.raises(ValueError):
        calc_ap(md, min_recall=0.1, min_precision=1.0)
    with pytest.raises(ValueError):
        calc_tp(md, 0.1, "speed_err")


def test_too_many_predictions_per_sample_is_refused():
    gt, _ = scene(np.random.default_rng(4), n_samples=1)
    boxes = np.tile([[1.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.0]], (501, 1))
    pred = EvalBoxes.from_boxes(["s0"] * 501, ["car"] * 501, boxes, score=np.ones(501), source="preds.json")
    with pytest.raises(DataError, match="501 predictions"):
        evaluate(gt, pred)


def test_config_validation():
    with pytest.raises(ConfigError, match="class_range"):
        DetectionConfig(class_range={"car": 50.0})
    with pytest.raises(ConfigError, match="dist_th_tp"):
        DetectionConfig(dist_th_tp=3.0)
    with pytest.raises(ConfigError, match="dist_fcn"):
        DetectionConfig(dist_fcn="manhattan")
    assert DetectionConfig.cvpr_2019().serialize()["dist_ths"] == [0.5, 1.0, 2.0, 4.0]


def test_evaluate_with_iou_matching():
    gt, _ = scene(np.random.default_rng(6), noise=0.0)
    shifted = gt.to_boxes()
    # slide every box by 30% of its length along its heading: IoU = 0.7 / 1.3 = 0.54
    shifted[:, :2] += 0.3 * shifted[:, 3:4] * np.c_[np.cos(shifted[:, 6]), np.sin(shifted[:, 6])]
    pred = EvalBoxes.from_boxes(gt.sample, gt.name, shifted, score=np.linspace(1, 0.5, len(gt)))
    cfg = DetectionConfig(dist_fcn="iou_3d", dist_ths=(0.1, 0.5, 0.9), dist_th_tp=0.5)  # IoU > 0.9, 0.5, 0.1
    m = evaluate(gt, pred, cfg)
    aps = {th: np.mean([m.label_aps[c][th] for c in CLASSES]) for th in cfg.dist_ths}
    assert aps[0.1] == 0.0 and aps[0.5] == pytest.approx(1.0) and aps[0.9] == pytest.approx(1.0)


# ------------------------------------------------------------------ tables
def test_tables_render_every_class_and_split_columns():
    gt, pred = scene(np.random.default_rng(5))
    m = evaluate(gt, pred)
    split = SPLITS["novel4"]
    table = per_class_table(m, split)
    lines = table.splitlines()
    assert len(lines) == 2 + len(CLASSES) + 1
    assert lines[0].startswith("| Class | Split | AP | AP@0.5 | AP@1 | AP@2 | AP@4 | ATE |")
    cone = next(line for line in lines if line.startswith("| traffic_cone"))
    assert "| unseen |" in cone and cone.count("n/a") == 3
    assert f"{m.mean_ap:.3f}" in lines[-1]
    summary = summary_table(m, split)
    assert f"{m.nd_score:.3f}" in summary and f"{m.ap_unseen(split):.3f}" in summary
    comp = comparison_table({"ours": m, "half": m}, split)
    assert "Bus*" in comp and "| Car |" in comp.splitlines()[0] + " " and f"{100 * m.mean_ap:.1f}" in comp


def test_split_groups_and_masks_of_class_names():
    from labelfactory.classes import Split

    part = Split("part", seen=("car", "bicycle"), unseen=("bus",))
    names = np.array(["car", "bus", "truck", "bicycle", "bus"])
    assert part.seen_mask(names).tolist() == [True, False, False, True, False]
    assert part.unseen_mask(names).tolist() == [False, True, False, False, True]
    assert part.seen_mask([]).dtype == bool and part.seen_mask([]).shape == (0,)
    assert [part.group(c) for c in ("car", "bus", "truck")] == ["seen", "unseen", None]
    novel4 = SPLITS["novel4"]
    assert (novel4.seen_mask(CLASSES) == ~novel4.unseen_mask(CLASSES)).all()
    assert novel4.unseen_mask(CLASSES).sum() == len(novel4.unseen)
