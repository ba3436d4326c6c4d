"""Properties of the box convention helpers against brute-force loops."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labelfactory.geometry.boxes import (
    as_boxes,
    bev_corners,
    box_corners,
    count_points_in_boxes,
    normalize_yaw,
    points_in_boxes,
    points_to_box_local,
    rotation_z,
    transform_boxes,
    transform_points,
)
from tests.geometry.geometry_strategies import box, boxes, rotation_loop_corners, yaw

points = st.integers(0, 60).flatmap(
    lambda n: st.lists(st.tuples(*[st.floats(-5.0, 5.0)] * 3), min_size=n, max_size=n)
).map(lambda rows: np.array(rows, dtype=np.float64).reshape(-1, 3))


def rigid_z(angle: float, t: tuple[float, float, float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation_z(np.array(angle))
    m[:3, 3] = t
    return m


@settings(max_examples=60, deadline=None)
@given(boxes(max_size=6))
def test_corners_match_rotation_loop(b):
    corners = box_corners(b)
    assert corners.shape == (b.shape[0], 8, 3)
    for k in range(b.shape[0]):
        np.testing.assert_allclose(corners[k], rotation_loop_corners(b[k]), atol=1e-12)
    np.testing.assert_array_equal(bev_corners(b), corners[:, :4, :2])


@settings(max_examples=60, deadline=None)
@given(box(sizes=st.floats(0.05, 6.0)))
def test_bev_corners_are_counter_clockwise_with_area_lw(b):
    c = bev_corners(b)[0]
    x, y = c[:, 0], c[:, 1]
    signed = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert signed == pytest.approx(b[3] * b[4], rel=1e-9)
    # corners 0, 1 are the front ones: their midpoint sits l/2 ahead of the centre along the heading
    front = (c[0] + c[1]) / 2 - b[:2]
    np.testing.assert_allclose(front, b[3] / 2 * np.array([math.cos(b[6]), math.sin(b[6])]), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(points, boxes(max_size=5), st.sampled_from([0.0, 0.25, -0.1]))
def test_points_in_boxes_matches_per_point_loop(p, b, margin):
    mask = points_in_boxes(p, b, margin=margin)
    assert mask.shape == (b.shape[0], p.shape[0]) and mask.dtype == bool
    for i in range(b.shape[0]):
        x, y, z, l, w, h, a = b[i]
        for j in range(p.shape[0]):
            dx, dy = p[j, 0] - x, p[j, 1] - y
            lx = math.cos(a) * dx + math.sin(a) * dy
            ly = -math.sin(a) * dx + math.cos(a) * dy
            lz = p[j, 2] - z
            half = (l / 2 + margin, w / 2 + margin, h / 2 + margin)
            loose = all(abs(c) <= e + 1e-9 for c, e in zip((lx, ly, lz), half))
            tight = all(abs(c) <= e - 1e-9 for c, e in zip((lx, ly, lz), half))
            if loose == tight:  # otherwise it lies on a face within rounding: either answer is right
                assert mask[i, j] == loose


@settings(max_examples=60, deadline=None)
@given(points, boxes(max_size=5), st.sampled_from([0.0, 0.5, 1.0, -0.1]))
def test_count_points_in_boxes_equals_mask_sum(p, b, margin):
    np.testing.assert_array_equal(count_points_in_boxes(p, b, margin), points_in_boxes(p, b, margin).sum(axis=1))


def test_count_points_with_margin_reaches_rotated_corners():
    # Regression: the BEV pre-filter radius must cover the margin-grown corners of rotated boxes.
    b = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 2.0, math.pi / 4]])
    p = np.array([[1.3, 0.0, 0.0]])  # inside the 2 x 2 grown square rotated by 45 deg
    assert points_in_boxes(p, b, margin=1.0)[0, 0]
    assert count_points_in_boxes(p, b, margin=1.0)[0] == 1


@settings(max_examples=60, deadline=None)
@given(points, boxes(min_size=1, max_size=4))
def test_points_to_box_local_inverts_the_box_pose(p, b):
    local = points_to_box_local(p, b)
    rot = rotation_z(b[:, 6])
    back = np.einsum("nij,npj->npi", rot, local) + b[:, None, :3]
    np.testing.assert_allclose(back, np.broadcast_to(p, back.shape), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(boxes(max_size=6), yaw, st.tuples(*[st.floats(-50.0, 50.0)] * 3))
def test_transform_boxes_round_trip_and_moves_corners(b, angle, t):
    m = rigid_z(angle, t)
    moved = transform_boxes(b, m)
    assert np.all((moved[:, 6] >= -math.pi) & (moved[:, 6] < math.pi))
    # corners of the moved boxes are the moved corners (same order: yaw is rotated, not flipped)
    moved_corners = transform_points(box_corners(b).reshape(-1, 3), m).reshape(-1, 8, 3)
    np.testing.assert_allclose(box_corners(moved), moved_corners, atol=1e-9)
    back = transform_boxes(moved, np.linalg.inv(m))
    np.testing.assert_allclose(back[:, :6], b[:, :6], atol=1e-9)
    np.testing.assert_allclose(np.cos(back[:, 6] - b[:, 6]), 1.0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(-1e3, 1e3))
def test_normalize_yaw_range_and_equivalence(a):
    n = float(normalize_yaw(a))
    assert -math.pi <= n < math.pi
    assert math.cos(n - a) == pytest.approx(1.0, abs=1e-9)


def test_as_boxes_accepts_single_and_extra_columns_rejects_bad_shapes():
    assert as_boxes(np.arange(7.0)).shape == (1, 7)
    assert as_boxes(np.zeros((3, 9))).shape == (3, 7)
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        as_boxes(np.zeros((3, 6)))
    with pytest.raises(ValueError):
        as_boxes(np.zeros(5))


def test_empty_inputs():
    assert box_corners(np.zeros((0, 7))).shape == (0, 8, 3)
    assert points_in_boxes(np.zeros((0, 3)), np.zeros((2, 7))).shape == (2, 0)
    assert count_points_in_boxes(np.zeros((4, 3)), np.zeros((0, 7))).shape == (0,)

