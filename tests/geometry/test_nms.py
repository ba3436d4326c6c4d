"""NMS against a textbook pure-Python greedy reference, on both internal code paths."""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labelfactory.errors import ConfigError, DataError
from labelfactory.geometry import nms as nms_module
from labelfactory.geometry.iou import bev_iou, iou_2d, iou_3d
from labelfactory.geometry.nms import batched_nms_2d, class_aware_nms, nms_2d, nms_bev
from tests.geometry.geometry_strategies import boxes, greedy_reference

# Crowded little scenes: centres in a 6 m square, so many pairs overlap.
scene = st.integers(0, 40).flatmap(
    lambda n: st.tuples(
        boxes(min_size=n, max_size=n),
        # few distinct scores so ties (broken by the lower index) are common
        st.lists(st.sampled_from([0.1, 0.3, 0.5, 0.7, 0.9]) | st.floats(0, 1), min_size=n, max_size=n),
        st.lists(st.sampled_from(["car", "truck", "pedestrian"]), min_size=n, max_size=n),
    )
)
threshold = st.floats(0.01, 0.95)


# Each property runs through the blocked sparse pass (default blocks, and blocks of 3 pairs so
# that sources of one block suppress each other) and through the per-keep fallback loop (a pair
# budget of 0 forces it).
both_paths = pytest.mark.parametrize(
    "budget, block", [(nms_module.PAIR_BUDGET, nms_module._BLOCK_PAIRS), (nms_module.PAIR_BUDGET, 3), (0, 1)],
    ids=["sparse", "small-blocks", "crowded"],
)


@contextmanager
def pair_budget(budget: int, block: int = nms_module._BLOCK_PAIRS):
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(nms_module, "PAIR_BUDGET", budget)
        mp.setattr(nms_module, "_BLOCK_PAIRS", block)
        yield


@both_paths
@settings(max_examples=40, deadline=None)
@given(scene, threshold, st.sampled_from(["bev", "3d"]))
def test_nms_matches_greedy_reference_overall_and_per_label(budget, block, data, thr, mode):
    with pair_budget(budget, block):
        b, scores, labels = data
        iou = (bev_iou if mode == "bev" else iou_3d)(b, b)
        kept = nms_bev(b, scores, thr, mode=mode)
        assert kept.dtype == np.int64
        assert kept.tolist() == greedy_reference(iou, scores, thr)
        kept = class_aware_nms(b, scores, np.array(labels, dtype=object), thr, mode=mode)
        assert kept.tolist() == greedy_reference(iou, scores, thr, labels)
        # integer labels give the same answer as names
        codes = np.unique(np.array(labels), return_inverse=True)[1]
        assert class_aware_nms(b, scores, codes, thr, mode=mode).tolist() == kept.tolist()


@both_paths
@settings(max_examples=40, deadline=None)
@given(scene, threshold, st.integers(0, 45), st.integers(0, 45))
def test_pre_and_post_max(budget, block, data, thr, pre, post):
    with pair_budget(budget, block):
        b, scores, labels = data
        order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
        top = order[:pre]
        iou = bev_iou(b, b)
        sub_iou = iou[np.ix_(top, top)]
        expected = [top[k] for k in greedy_reference(sub_iou, [scores[i] for i in top], thr)][:post]
        assert nms_bev(b, scores, thr, pre_max=pre, post_max=post).tolist() == expected
        # per label: the caps apply within each label
        lab = np.array(labels)
        expected_cls = []
        for name in sorted(set(labels)):
            idx = [i for i in order if lab[i] == name][:pre]
            sub = iou[np.ix_(idx, idx)]
            expected_cls += [idx[k] for k in greedy_reference(sub, [scores[i] for i in idx], thr)][:post]
        expected_cls.sort(key=lambda i: (-scores[i], i))
        assert class_aware_nms(b, scores, lab, thr, pre_max=pre, post_max=post).tolist() == expected_cls


def test_ties_keep_the_lower_index_and_suppression_is_strict():
    b = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]] * 3)
    assert nms_bev(b, [0.5, 0.5, 0.5], 0.5).tolist() == [0]
    assert nms_bev(b, [0.5, 0.9, 0.5], 0.5).tolist() == [1]
    # IoU exactly equal to the threshold does not suppress
    assert nms_bev(b, [0.5, 0.5, 0.5], 1.0).tolist() == [0, 1, 2]
    half = b[:2].copy()
    half[1, 0] = 4.0 / 3.0  # shifted by a third of the length: IoU = (8/3 * 2) / (16 - 16/3) = 0.5
    assert bev_iou(half[:1], half[1:])[0, 0] == pytest.approx(0.5, abs=1e-12)
    assert nms_bev(half, [0.9, 0.8], 0.49).tolist() == [0]
    assert nms_bev(half, [0.9, 0.8], 0.51).tolist() == [0, 1]


def test_zero_threshold_and_degenerate_boxes():
    b = np.array([
        [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],
        [3.9, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],   # overlaps box 0 by 0.1 m
        [8.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],   # overlaps box 1 only (0.1 m of 4.1)
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],   # zero-size: never suppresses or is suppressed
    ])
    assert nms_bev(b, [0.9, 0.8, 0.7, 0.95], 0.0).tolist() == [3, 0, 2]
    assert nms_bev(np.zeros((0, 7)), np.zeros(0), 0.5).tolist() == []
    assert nms_bev(b[:1], [0.3], 0.5).tolist() == [0]


def test_many_boxes_both_paths_agree():
    rng = np.random.default_rng(1)
    n = 1500
    b = np.column_stack([rng.uniform(-50, 50, (n, 2)), rng.uniform(-1, 1, n), rng.uniform(0.5, 5, (n, 3)),
                         rng.uniform(-np.pi, np.pi, n)])
    scores = rng.random(n)
    sparse = nms_bev(b, scores, 0.1)
    iou = bev_iou(b, b)
    assert sparse.tolist() == greedy_reference(iou, scores.tolist(), 0.1)
    with pair_budget(0):
        assert nms_bev(b, scores, 0.1).tolist() == sparse.tolist()


def test_bad_arguments_raise_labelfactory_errors():
    b = np.zeros((2, 7))
    with pytest.raises(ConfigError, match="mode"):
        nms_bev(b, [1, 2], 0.5, mode="2d")
    with pytest.raises(ConfigError, match=r"\[0, 1\]"):
        nms_bev(b, [1, 2], 1.5)
    with pytest.raises(ConfigError, match="pre_max"):
        nms_bev(b, [1, 2], 0.5, pre_max=-1)
    with pytest.raises(DataError, match="scores"):
        nms_bev(b, [1, 2, 3], 0.5)
    with pytest.raises(DataError, match="NaN"):
        nms_bev(b, [1, np.nan], 0.5)
    with pytest.raises(DataError, match="labels"):
        class_aware_nms(b, [1, 2], ["car"], 0.5)
    with pytest.raises(DataError, match="groups"):
        batched_nms_2d(np.zeros((2, 4)), [1, 2], [0], 0.5)


# ---------------------------------------------------------------------------- image boxes

image_scene = st.integers(0, 40).flatmap(
    lambda n: st.tuples(
        st.lists(st.tuples(st.floats(0, 200), st.floats(0, 200), st.floats(0, 80), st.floats(0, 80)),
                 min_size=n, max_size=n).map(
            lambda r: np.array([[x, y, x + w, y + h] for x, y, w, h in r], dtype=np.float64).reshape(-1, 4)),
        st.lists(st.sampled_from([0.2, 0.6]) | st.floats(0, 1), min_size=n, max_size=n),
        st.lists(st.integers(0, 2), min_size=n, max_size=n),
    )
)


def python_iou_2d(a, b) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - iw * ih
    return iw * ih / union if union > 0 else 0.0


@both_paths
@settings(max_examples=40, deadline=None)
@given(image_scene, threshold)
def test_nms_2d_and_batched_match_reference(budget, block, data, thr):
    with pair_budget(budget, block):
        r, scores, groups = data
        iou = [[python_iou_2d(x, y) for y in r] for x in r]
        assert nms_2d(r, scores, thr).tolist() == greedy_reference(iou, scores, thr)
        assert batched_nms_2d(r, scores, groups, thr).tolist() == greedy_reference(iou, scores, thr, groups)
        np.testing.assert_allclose(iou_2d(r, r), np.array(iou).reshape(len(r), len(r)), atol=1e-12)
