"""Open3D oriented-box conversion, checked against points_in_boxes."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labelfactory.errors import DataError
from labelfactory.geometry.boxes import points_in_boxes, points_to_box_local
from labelfactory.geometry.o3d import from_o3d_obb, to_o3d_obb
from tests.geometry.geometry_strategies import box, positive_size


@settings(max_examples=60, deadline=None)
@given(box(sizes=positive_size), st.integers(0, 2**31 - 1))
def test_o3d_obb_contains_the_same_points(b, seed):
    rng = np.random.default_rng(seed)
    pts = b[:3] + rng.uniform(-4.0, 4.0, (400, 3))
    local = points_to_box_local(pts, b)[0]
    on_face = np.any(np.abs(np.abs(local) - b[3:6] / 2) < 1e-7, axis=1)
    pts = pts[~on_face]  # points on a face are inside or not by rounding only
    obb = to_o3d_obb(b)
    idx = obb.get_point_indices_within_bounding_box(o3d.utility.Vector3dVector(pts))
    expected = np.flatnonzero(points_in_boxes(pts, b)[0])
    np.testing.assert_array_equal(np.sort(np.asarray(idx, dtype=np.int64)), expected)


@settings(max_examples=60, deadline=None)
@given(box(sizes=positive_size))
def test_round_trip(b):
    back = from_o3d_obb(to_o3d_obb(b))
    np.testing.assert_allclose(back[:6], b[:6], atol=1e-12)
    assert math.cos(back[6] - b[6]) == pytest.approx(1.0, abs=1e-12)
    assert -math.pi <= back[6] < math.pi


def test_from_o3d_obb_accepts_any_axis_order():
    b = np.array([1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.4])
    obb = to_o3d_obb(b)
    R = np.asarray(obb.R)
    # same box with axes listed as (height, width, -length): extents follow the columns
    permuted = o3d.geometry.OrientedBoundingBox(obb.center, np.column_stack([R[:, 2], R[:, 1], -R[:, 0]]),
                                                np.array([1.5, 2.0, 4.0]))
    back = from_o3d_obb(permuted)
    # heading is the first non-vertical column (the width axis here): same box, l/w swapped, yaw + 90 deg
    np.testing.assert_allclose(back[:6], [1.0, 2.0, 0.5, 2.0, 4.0, 1.5])
    assert math.cos(back[6] - (b[6] + math.pi / 2)) == pytest.approx(1.0)
    pts = np.random.default_rng(0).uniform(-3, 5, (2000, 3))
    np.testing.assert_array_equal(points_in_boxes(pts, back), points_in_boxes(pts, b))


def test_tilted_obb_is_rejected_unless_allowed_and_colour_is_set():
    tilt = 0.1
    R = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(tilt), -math.sin(tilt)], [0.0, math.sin(tilt), math.cos(tilt)]])
    obb = o3d.geometry.OrientedBoundingBox(np.zeros(3), R, np.array([4.0, 2.0, 1.0]))
    with pytest.raises(DataError, match="tilted"):
        from_o3d_obb(obb)
    np.testing.assert_allclose(from_o3d_obb(obb, max_tilt=0.2), [0, 0, 0, 4, 2, 1, 0], atol=1e-12)
    coloured = to_o3d_obb(np.array([0, 0, 0, 1, 1, 1, 0.0]), color=(1.0, 0.0, 0.0))
    np.testing.assert_allclose(np.asarray(coloured.color), [1.0, 0.0, 0.0])
    with pytest.raises(DataError, match="one box"):
        to_o3d_obb(np.zeros((2, 7)))
