"""Equality with nuscenes-devkit 1.2.0 on stored goldens (regenerate: tools/make_eval_goldens.py)."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from tests.eval.eval_golden_io import FUZZ_NAMES, fuzz_inputs, load_golden, mock_class_boxes, nan_array

from labelfactory.classes import CLASSES
from labelfactory.eval import (
    TP_EXCLUSIONS,
    TP_METRICS,
    DetectionConfig,
    DetectionMetrics,
    accumulate,
    bike_rack_mask,
    calc_ap,
    calc_tp,
    class_range_mask,
    evaluate,
)

TOL = 1e-12
CURVES = ("precision", "confidence", "trans_err", "vel_err", "scale_err", "orient_err", "attr_err")


def assert_close(ours: float, theirs: float | None, what: str) -> None:
    if theirs is None:  # NaN in the golden
        assert math.isnan(ours), f"{what}: expected NaN, got {ours}"
    else:
        assert abs(ours - theirs) <= TOL, f"{what}: ours {ours!r} devkit {theirs!r}"


def assert_metrics_equal(m: DetectionMetrics, ref: dict) -> None:
    for c in CLASSES:
        for th, ap in m.label_aps[c].items():
            assert_close(ap, ref["label_aps"][c][str(th)], f"AP {c}@{th}")
        for k, v in m.label_tp_errors[c].items():
            assert_close(v, ref["label_tp_errors"][c][k], f"{k} {c}")
        assert_close(m.mean_dist_aps[c], ref["mean_dist_aps"][c], f"mean AP {c}")
    for k in TP_METRICS:
        assert_close(m.tp_errors[k], ref["tp_errors"][k], f"m{k}")
        assert_close(m.tp_scores[k], ref["tp_scores"][k], f"score {k}")
    assert_close(m.mean_ap, ref["mean_ap"], "mAP")
    assert_close(m.nd_score, ref["nd_score"], "NDS")


def assert_curves_equal(md, ref: dict, what: str) -> None:
    for k in CURVES:
        theirs = nan_array(ref[k])
        np.testing.assert_allclose(getattr(md, k), theirs, rtol=0, atol=TOL, err_msg=f"{what} {k}")


# ------------------------------------------------------------------ the devkit's own unit test
@pytest.fixture(scope="module")
def mock():
    return mock_class_boxes()


def test_mock_generator_reproduces_the_devkit_random_stream(mock):
    fingerprint = load_golden("devkit_mock")["fingerprint"]
    for c, (gt, pred, gt_cols, pred_cols) in mock.items():
        for label, boxes, cols in (("gt", gt, gt_cols), ("pred", pred, pred_cols)):
            fp = fingerprint[c][label]
            assert len(boxes) == fp["count"]
            assert float(np.sum(boxes.translation)) == pytest.approx(fp["translation_sum"], abs=1e-9)
            assert float(np.sum(boxes.size)) == pytest.approx(fp["size_sum"], abs=1e-9)
            assert float(np.sum(cols["rotation"])) == pytest.approx(fp["rotation_sum"], abs=1e-9)
            assert float(np.sum(boxes.velocity)) == pytest.approx(fp["velocity_sum"], abs=1e-9)
            assert float(np.sum(boxes.score)) == pytest.approx(fp["score_sum"], abs=1e-9)
            assert float(np.sum(boxes.ego_translation)) == pytest.approx(fp["ego_sum"], abs=1e-9)
            assert hashlib.sha256("|".join(boxes.attribute.tolist()).encode()).hexdigest() == fp["attributes_sha256"]
            first = fp["first"]
            assert boxes.translation[0].tolist() == first["translation"]
            assert boxes.size[0].tolist() == first["size"] and boxes.score[0] == first["detection_score"]
            # our quaternion_yaw against the devkit's on these random non-unit quaternions
            np.testing.assert_allclose(boxes.yaw[:20], fp["yaw_head"], rtol=0, atol=TOL)
            assert float(np.sum(boxes.yaw)) == pytest.approx(fp["yaw_sum"], abs=1e-9)


def test_devkit_nd_score_unit_test_value(mock):
    """``test_algo.py::test_nd_score``: every threshold accumulated at 2 m, NDS 0.08606662159639042."""
    golden = load_golden("devkit_mock")
    cfg = DetectionConfig.cvpr_2019()
    metrics = DetectionMetrics(cfg, CLASSES)
    for c, (gt, pred, _, _) in mock.items():
        md = accumulate(gt, pred, c, dist_th=2.0)
        assert_curves_equal(md, golden["metric_data"][c], f"mock {c}")
        metrics.label_aps[c] = {th: calc_ap(md, cfg.min_recall, cfg.min_precision) for th in cfg.dist_ths}
        metrics.label_tp_errors[c] = {
            k: math.nan if k in TP_EXCLUSIONS.get(c, ()) else calc_tp(md, cfg.min_recall, k) for k in TP_METRICS
        }
    assert_metrics_equal(metrics, golden["metrics"])
    assert abs(metrics.nd_score - 0.08606662159639042) <= TOL


# ------------------------------------------------------------------ randomised scenes
@pytest.mark.parametrize("name", FUZZ_NAMES)
def test_filtering_equals_devkit(name):
    golden = load_golden(name)
    gt, pred, racks = fuzz_inputs(golden)
    cfg = DetectionConfig.cvpr_2019()
    for boxes, key in ((gt, "gt_keep"), (pred, "pred_keep")):
        keep = class_range_mask(boxes, cfg.class_range) & (boxes.num_pts != 0) & bike_rack_mask(boxes, racks)
        np.testing.assert_array_equal(keep, np.array(golden["devkit"][key], dtype=bool))


@pytest.mark.parametrize("name", FUZZ_NAMES)
def test_evaluate_equals_devkit(name):
    golden = load_golden(name)
    gt, pred, racks = fuzz_inputs(golden, yaw_source="devkit")
    metrics = evaluate(gt, pred, bike_racks=racks)
    assert_metrics_equal(metrics, golden["devkit"]["metrics"])
    for key, ref in golden["devkit"]["metric_data"].items():
        c, th = key.split(":")
        assert_curves_equal(metrics.metric_data[(c, float(th))], ref, f"{name} {key}")


@pytest.mark.parametrize("name", FUZZ_NAMES)
def test_evaluate_equals_devkit_from_quaternions(name):
    """Same, converting the stored quaternions (some tilted) with our quaternion_yaw."""
    golden = load_golden(name)
    gt, pred, racks = fuzz_inputs(golden, yaw_source="ours")
    np.testing.assert_allclose(gt.yaw, nan_array(golden["devkit"]["gt_yaw"]), rtol=0, atol=TOL)
    np.testing.assert_allclose(pred.yaw, nan_array(golden["devkit"]["pred_yaw"]), rtol=0, atol=TOL)
    assert_metrics_equal(evaluate(gt, pred, bike_racks=racks), golden["devkit"]["metrics"])


def test_goldens_exercise_the_tricky_cases():
    """The fixtures must contain what they claim, or the equality tests prove little."""
    for name in FUZZ_NAMES:
        golden = load_golden(name)
        gt, pred, racks = fuzz_inputs(golden)
        assert len(pred) - len(np.unique(pred.score)) > len(pred) // 2, "many tied scores"
        assert np.isnan(gt.velocity).any() and (gt.attribute == "").any() and (gt.num_pts == 0).any()
        assert not class_range_mask(gt).all() and not bike_rack_mask(gt, racks).all()
        assert racks and len(golden["results"]) > len({*pred.sample.tolist()})  # a sample without predictions
    # a class without GT and one without predictions (fuzz_1)
    gt, pred, _ = fuzz_inputs(load_golden("fuzz_1"))
    assert "trailer" not in gt.name and "construction_vehicle" not in pred.name
