"""Matching semantics (ties, strict thresholds, sample order) and the devkit's simple AP/TP cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labelfactory.eval import EvalBoxes, accumulate, calc_ap, calc_tp, match
from labelfactory.eval.matching import center_distance
from labelfactory.eval.reference import reference_accumulate

CURVES = ("precision", "confidence", "trans_err", "vel_err", "scale_err", "orient_err", "attr_err")


def boxes(rows: list[dict]) -> EvalBoxes:
    """Rows of ``{sample, xy, name='car', score=-1, size=(1,1,1), yaw=0, vel=(0,0), attr='vehicle.parked'}``."""
    def col(key, default):
        return [r.get(key, default) for r in rows]

    xy = np.array(col("xy", (0.0, 0.0)), dtype=float).reshape(-1, 2)
    return EvalBoxes(
        sample=col("sample", "s1"), name=col("name", "car"),
        translation=np.c_[xy, np.ones(len(rows))], size=np.array(col("size", (1.0, 1.0, 1.0)), dtype=float),
        yaw=np.array(col("yaw", 0.0), dtype=float), velocity=np.array(col("vel", (0.0, 0.0)), dtype=float),
        attribute=col("attr", "vehicle.parked"), score=np.array(col("score", -1.0), dtype=float),
    )


def ap_of(gt_rows, pred_rows, name="car", dist_th=2.0) -> float:
    return calc_ap(accumulate(boxes(gt_rows), boxes(pred_rows), name, dist_th))


# ------------------------------------------------------------------ the devkit's TestAPSimple
CAR1 = {"xy": (1, 1), "score": 1.0}
CAR2 = {"xy": (3, 3), "score": 0.7}
BIKE1 = {"xy": (5, 5), "name": "bicycle", "score": 1.0}


def test_devkit_simple_ap_cases():
    assert ap_of([CAR1], [CAR1]) == pytest.approx(1.0, abs=0.01)
    assert ap_of([CAR1, CAR2], [CAR1]) == pytest.approx(0.4 / 0.9, abs=0.01)
    assert ap_of([CAR1], [CAR1, CAR2]) == pytest.approx(1.0, abs=0.01)
    assert ap_of([CAR2], [CAR1, CAR2]) == pytest.approx((0.8 * 0.4) / 2 / (0.9 * 0.9), abs=0.01)
    assert ap_of([CAR1], [CAR1, BIKE1]) == pytest.approx(1.0, abs=0.01)
    two = [{**CAR1, "sample": "a"}, {**CAR2, "sample": "b"}]
    assert ap_of(two, two) == pytest.approx(1.0, abs=0.01)
    assert ap_of(two, two[:1]) == pytest.approx(0.4 / 0.9, abs=0.01)
    assert ap_of([], [CAR1]) == 0.0 and ap_of([CAR1], []) == 0.0 and ap_of([], []) == 0.0


def test_devkit_simple_tp_cases():
    gt1, gt2 = {"xy": (1, 1)}, {"xy": (10, 10), "size": (2, 2, 2)}
    gt3 = {"xy": (20, 20), "size": (2, 4, 2)}
    p1, p2 = {"xy": (1, 1), "score": 1.0}, {"xy": (11, 10), "size": (2, 2, 2), "score": 0.9}
    p3 = {"xy": (100, 10), "size": (2, 2, 2), "score": 0.8}
    p4 = {"xy": (20, 20), "size": (2, 4, 2), "score": 0.7}

    def ate(g, p):
        return calc_tp(accumulate(boxes(g), boxes(p), "car", 2.0), 0.1, "trans_err")

    assert ate([gt2], [p2]) == pytest.approx(1.0, abs=0.01)
    target = ((0 + 0) / 2 + (0 + 0.5) / 2) / (2 * 0.9)
    assert ate([gt1, gt2], [p1, p2]) == pytest.approx(target, abs=0.01)
    assert ate([gt1, gt2], [p1, p2, p3]) == pytest.approx(target, abs=0.01)
    target3 = ((0 + 0) / 2 + (0 + 0.5) / 2 + (0.5 + 0.33) / 2) / (3 * 0.9)
    assert ate([gt1, gt2, gt3], [p1, p2, p4]) == pytest.approx(target3, abs=0.01)
    # no match at all -> every TP error is 1
    md = accumulate(boxes([{"xy": (1, 1)}]), boxes([{"xy": (3, 3), "score": 1.0}]), "car", 2.0)
    assert [calc_tp(md, 0.1, m) for m in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")] == [1.0] * 5


# ------------------------------------------------------------------ order and tie rules
def test_score_tie_goes_to_the_later_prediction():
    """Two predictions with equal score compete for one GT: the later list index wins."""
    gt = boxes([{"xy": (0, 0)}])
    pred = boxes([{"xy": (0.1, 0), "score": 0.5}, {"xy": (1.5, 0), "score": 0.5}])
    m = match(gt, pred, "car", (2.0,))
    assert m.pred_rows.tolist() == [1, 0]  # processing order
    assert m.gt_rows[0].tolist() == [0, -1]  # row 1 (the worse one, later index) took the GT


def test_first_of_equidistant_gt_wins_and_threshold_is_strict():
    gt = boxes([{"xy": (-1, 0)}, {"xy": (1, 0)}, {"xy": (5, 0)}])
    pred = boxes([{"xy": (0, 0), "score": 0.9}, {"xy": (0, 0), "score": 0.8}, {"xy": (7, 0), "score": 0.7}])
    m = match(gt, pred, "car", (1.0, 2.0, 2.5))
    assert m.gt_rows[0].tolist() == [-1, -1, -1]  # distance 1.0 is not < 1.0
    assert m.gt_rows[1].tolist() == [0, 1, -1]  # first equidistant GT (row 0) goes first; 2.0 not < 2.0
    assert m.gt_rows[2].tolist() == [0, 1, 2]
    assert m.matched_gt_rows(2.5).tolist() == [0, 1, 2] and m.is_tp(1.0).sum() == 0


def test_cross_sample_ties_follow_sample_order():
    """Equal scores in two samples: the sample concatenated later is processed first."""
    gt = boxes([{"sample": "a", "xy": (0, 0)}, {"sample": "b", "xy": (0, 0)}])
    pred = boxes([{"sample": "a", "xy": (0, 0), "score": 0.5}, {"sample": "b", "xy": (5, 0), "score": 0.5}])
    default = accumulate(gt, pred, "car", 2.0)  # order a, b: b's FP first -> precision 0.3 at recall 0.3
    flipped = accumulate(gt, pred, "car", 2.0, sample_order=["b", "a"])  # a's TP first
    assert default.precision[30] == pytest.approx(0.3) and flipped.precision[30] == pytest.approx(1.0)
    reference = reference_accumulate(gt, pred, "car", 2.0)
    np.testing.assert_array_equal(default.precision, reference.precision)


def test_row_permutation_with_sample_order_changes_nothing():
    rng = np.random.default_rng(5)
    gt, pred = random_scene(rng, 8, 40, 80)
    samples = pred.samples()
    # a random merge of the samples' rows: interleaved, but each sample keeps its row order
    queues = {s: list(np.flatnonzero(pred.sample == s)) for s in samples}
    draw = np.concatenate([[s] * len(q) for s, q in queues.items()])
    rng.shuffle(draw)
    shuffled = pred.select(np.array([queues[s].pop(0) for s in draw]))
    assert shuffled.samples() != samples
    for c in ("car", "truck"):
        a = accumulate(gt, pred, c, 1.0)
        b = accumulate(gt, shuffled, c, 1.0, sample_order=samples)
        for k in CURVES:
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))


def test_unknown_sample_in_sample_order_is_an_error():
    from labelfactory.errors import DataError

    with pytest.raises(DataError, match="not in sample_order"):
        accumulate(boxes([CAR1]), boxes([CAR1]), "car", 2.0, sample_order=["other"])


# ------------------------------------------------------------------ vectorised == per-box loop
def random_scene(rng, n_samples, n_gt, n_pred, classes=("car", "truck", "barrier")):
    def make(n, pred):
        s = np.array([f"s{i}" for i in rng.integers(0, n_samples, n)])
        vel = rng.normal(size=(n, 2))
        vel[rng.random(n) < 0.2] = np.nan
        attrs = np.where(rng.random(n) < 0.2, "", rng.choice(["vehicle.moving", "vehicle.parked"], n))
        return EvalBoxes(
            s, rng.choice(classes, n), np.c_[np.round(rng.uniform(0, 8, (n, 2)), 1), np.zeros(n)],
            rng.uniform(0.5, 3, (n, 3)), rng.uniform(-3.2, 3.2, n), vel,
            attribute=np.where(np.isin(rng.choice(classes, n), ["barrier"]), "", attrs),
            score=np.round(rng.random(n), 1) if pred else None,
        )

    return make(n_gt, False), make(n_pred, True)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_samples=st.integers(1, 6), n_gt=st.integers(0, 40),
       n_pred=st.integers(0, 60), dist_th=st.sampled_from([0.5, 1.0, 2.0, 4.0]))
def test_vectorised_matches_the_per_box_devkit_loop(seed, n_samples, n_gt, n_pred, dist_th):
    rng = np.random.default_rng(seed)
    gt, pred = random_scene(rng, n_samples, n_gt, n_pred)
    for c in ("car", "truck", "barrier"):
        ours, ref = accumulate(gt, pred, c, dist_th), reference_accumulate(gt, pred, c, dist_th)
        for k in CURVES:
            np.testing.assert_array_equal(getattr(ours, k), getattr(ref, k), err_msg=f"{c} {k}")


def test_generic_distance_path_equals_the_centre_fast_path():
    rng = np.random.default_rng(11)
    gt, pred = random_scene(rng, 6, 50, 90)

    def pairwise_centre(p: EvalBoxes, g: EvalBoxes) -> np.ndarray:  # not `is center_distance`
        return center_distance(p, g)

    for th in (0.5, 2.0):
        fast = match(gt, pred, "car", (th,))
        generic = match(gt, pred, "car", (th,), dist_fcn=pairwise_centre)
        np.testing.assert_array_equal(fast.gt_rows, generic.gt_rows)


def test_bad_distance_function_shape_is_reported():
    from labelfactory.errors import DataError

    with pytest.raises(DataError, match="shape"):
        match(boxes([CAR1]), boxes([CAR1]), "car", (2.0,), dist_fcn=lambda p, g: np.zeros(3))


def test_iou_distance_matches_on_overlap():
    iou = pytest.importorskip("labelfactory.geometry.iou", reason="labelfactory.geometry.iou not written yet")
    assert hasattr(iou, "iou_3d")
    gt = boxes([{"xy": (0, 0), "size": (2, 4, 2)}, {"xy": (10, 0), "size": (2, 4, 2)}])
    pred = boxes([{"xy": (0.2, 0), "size": (2, 4, 2), "score": 0.9}, {"xy": (12, 0), "size": (2, 4, 2), "score": 0.8}])
    m = match(gt, pred, "car", (1 - 0.5,), dist_fcn="iou_3d")  # IoU > 0.5
    assert m.gt_rows[0].tolist() == [0, -1]
    md = accumulate(gt, pred, "car", 1 - 0.5, dist_fcn="iou_3d")
    assert md.max_recall == pytest.approx(0.5)
