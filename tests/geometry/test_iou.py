"""Exact overlaps against shapely polygons, Monte Carlo, and the degenerate cases."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import MultiPoint, Polygon, box as shapely_rect

from labelfactory.errors import DataError
from labelfactory.geometry.boxes import points_in_boxes
from labelfactory.geometry import iou as iou_module
from labelfactory.geometry.iou import (
    bev_iou,
    bev_iou_paired,
    bev_overlap_area,
    bev_overlap_area_paired,
    clip_polygons,
    iou_2d,
    iou_2d_paired,
    iou_3d,
    iou_3d_paired,
    may_overlap,
    polygon_areas,
    range_pairs,
)
from tests.geometry.geometry_strategies import (
    box,
    boxes,
    footprint,
    height_overlap,
    positive_size,
    shapely_area,
    shapely_bev_iou,
    shapely_iou_3d,
    yaw,
)

ATOL = 1e-9


@pytest.fixture(autouse=True)
def _numpy_warnings_are_errors():
    with np.errstate(divide="raise", invalid="raise"), warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        yield


@settings(max_examples=80, deadline=None)
@given(boxes(max_size=6), boxes(max_size=6))
def test_bev_overlap_area_matches_shapely(a, b):
    area = bev_overlap_area(a, b)
    assert area.shape == (a.shape[0], b.shape[0])
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            assert area[i, j] == pytest.approx(shapely_area(a[i], b[j]), abs=ATOL)


@settings(max_examples=80, deadline=None)
@given(boxes(max_size=6), boxes(max_size=6))
def test_bev_and_3d_iou_match_shapely(a, b):
    bev, v3 = bev_iou(a, b), iou_3d(a, b)
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            assert bev[i, j] == pytest.approx(shapely_bev_iou(a[i], b[j]), abs=ATOL)
            assert v3[i, j] == pytest.approx(shapely_iou_3d(a[i], b[j]), abs=ATOL)


@settings(max_examples=60, deadline=None)
@given(boxes(max_size=6), boxes(max_size=6))
def test_iou_is_symmetric_bounded_and_pi_symmetric(a, b):
    for f in (bev_iou, iou_3d):
        m = f(a, b)
        assert np.all((m >= 0) & (m <= 1))
        np.testing.assert_allclose(m, f(b, a).T, atol=ATOL)
        flipped = a.copy()
        flipped[:, 6] += math.pi
        np.testing.assert_allclose(f(flipped, b), m, atol=ATOL)


@settings(max_examples=60, deadline=None)
@given(boxes(min_size=1, max_size=8))
def test_paired_variants_equal_matrix_diagonals(a):
    b = a[::-1].copy()
    np.testing.assert_allclose(bev_overlap_area_paired(a, b), np.diag(bev_overlap_area(a, b)), atol=ATOL)
    np.testing.assert_allclose(bev_iou_paired(a, b), np.diag(bev_iou(a, b)), atol=ATOL)
    np.testing.assert_allclose(iou_3d_paired(a, b), np.diag(iou_3d(a, b)), atol=ATOL)


@settings(max_examples=60, deadline=None)
@given(box(sizes=positive_size))
def test_identical_boxes_have_iou_one(a):
    assert bev_iou(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert iou_3d(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert bev_overlap_area(a, a)[0, 0] == pytest.approx(a[3] * a[4], rel=1e-12)


@settings(max_examples=60, deadline=None)
@given(box(sizes=positive_size), st.floats(0.0, 2.0), st.sampled_from([0, 1]))
def test_touching_and_disjoint_boxes_have_iou_zero(a, gap, along_width):
    # b is a's copy moved by (its extent + gap) along a's heading or across it: shares an edge at gap 0
    ext = a[4] if along_width else a[3]
    direction = a[6] + (math.pi / 2 if along_width else 0.0)
    b = a.copy()
    b[0] += (ext + gap) * math.cos(direction)
    b[1] += (ext + gap) * math.sin(direction)
    assert bev_iou(a, b)[0, 0] == pytest.approx(0.0, abs=ATOL)
    assert iou_3d(a, b)[0, 0] == pytest.approx(0.0, abs=ATOL)
    stacked = a.copy()
    stacked[2] += a[5] + gap  # on top: full BEV overlap, no volume in common
    assert bev_iou(a, stacked)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert iou_3d(a, stacked)[0, 0] == pytest.approx(0.0, abs=ATOL)
    far = a.copy()
    far[0] += 20.0
    assert bev_iou(a, far)[0, 0] == 0.0 and iou_3d(a, far)[0, 0] == 0.0


@settings(max_examples=60, deadline=None)
@given(box(sizes=st.floats(1.0, 6.0)), st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(-1, 1), st.floats(-1, 1),
       yaw, st.floats(0.05, 1.0))
def test_fully_contained_box_gives_the_volume_ratio(outer, shrink, hshrink, u, v, inner_yaw, fill):
    # inner: any yaw, footprint inside the circle of radius r around a point of outer's interior
    half_l, half_w = outer[3] / 2, outer[4] / 2
    cx, cy = 0.5 * u * half_l, 0.5 * v * half_w
    r = min(half_l - abs(cx), half_w - abs(cy)) * (0.05 + 0.95 * shrink)
    diag_angle = math.atan2(fill, 1.0)
    l_in, w_in = 2 * r * math.cos(diag_angle), 2 * r * math.sin(diag_angle)
    c, s = math.cos(outer[6]), math.sin(outer[6])
    h_in = outer[5] * (0.05 + 0.9 * hshrink)
    z_in = outer[2] + (outer[5] - h_in) * (hshrink - 0.5)
    inner = np.array([outer[0] + c * cx - s * cy, outer[1] + s * cx + c * cy, z_in, l_in, w_in, h_in, inner_yaw])
    area_ratio = l_in * w_in / (outer[3] * outer[4])
    assert bev_overlap_area(inner, outer)[0, 0] == pytest.approx(l_in * w_in, rel=1e-9, abs=ATOL)
    assert bev_iou(inner, outer)[0, 0] == pytest.approx(area_ratio, rel=1e-9, abs=ATOL)
    assert iou_3d(outer, inner)[0, 0] == pytest.approx(area_ratio * h_in / outer[5], rel=1e-9, abs=ATOL)


@settings(max_examples=60, deadline=None)
@given(boxes(max_size=5), box(sizes=st.sampled_from([0.0]) | positive_size),
       st.sampled_from(["l", "w", "h", "all"]))
def test_zero_size_boxes_give_zero_without_warnings(others, degenerate, which):
    d = degenerate.copy()
    cols = {"l": [3], "w": [4], "h": [5], "all": [3, 4, 5]}[which]
    d[cols] = 0.0
    assert np.all(iou_3d(d, others) == 0.0) and np.all(iou_3d(others, d) == 0.0)
    assert np.all(iou_3d(d, d) == 0.0)
    if which != "h":
        assert np.all(bev_iou(d, others) == 0.0) and np.all(bev_overlap_area(others, d) == 0.0)
        assert bev_iou(d, d)[0, 0] == 0.0


@settings(max_examples=80, deadline=None)
@given(boxes(min_size=1, max_size=10), boxes(min_size=1, max_size=10))
def test_may_overlap_never_rejects_a_positive_overlap(a, b):
    n = min(len(a), len(b))
    a, b = a[:n], b[:n]
    ok = may_overlap(a, b, use_z=False)
    for k in range(n):
        area = shapely_area(a[k], b[k])
        if not ok[k]:
            assert area <= ATOL
        elif a[k, 3] * a[k, 4] > 0 and b[k, 3] * b[k, 4] > 0:
            assert area > -ATOL  # True is allowed for touching pairs


@settings(max_examples=40, deadline=None)
@given(boxes(max_size=12), boxes(max_size=12))
def test_chunked_evaluation_equals_one_batch(a, b):
    whole = iou_3d(a, b), bev_overlap_area(a, b)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(iou_module, "PAIR_CHUNK", 3)
        np.testing.assert_array_equal(iou_3d(a, b), whole[0])
        np.testing.assert_array_equal(bev_overlap_area(a, b), whole[1])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 20), st.integers(0, 6)), max_size=12), st.integers(1, 10))
def test_range_pairs_expands_every_range_once(ranges, chunk):
    lo = np.array([r[0] for r in ranges], dtype=np.int64)
    hi = lo + np.array([r[1] for r in ranges], dtype=np.int64)
    got = [(int(r), int(c)) for rows, cols in range_pairs(lo, hi, chunk) for r, c in zip(rows, cols)]
    assert got == [(r, c) for r in range(len(lo)) for c in range(lo[r], hi[r])]


MONTE_CARLO_CASES = [
    (np.array([0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3]), np.array([1.0, 0.5, 0.2, 3.0, 3.0, 1.0, -0.9])),
    (np.array([0.0, 0.0, 0.0, 4.5, 1.9, 1.6, 0.0]), np.array([0.2, -0.1, 0.1, 4.3, 2.0, 1.5, 0.15])),
    (np.array([5.0, -3.0, 1.0, 0.6, 0.6, 1.8, 1.0]), np.array([5.3, -3.2, 1.2, 1.0, 0.4, 1.7, 2.5])),
]


@pytest.mark.parametrize("a, b", MONTE_CARLO_CASES)
def test_iou_3d_agrees_with_monte_carlo(a, b):
    # uniform samples in a region around box a (which contains a, hence a ∩ b)
    rng = np.random.default_rng(0)
    n = 400_000
    half = np.array([0.5 * math.hypot(a[3], a[4])] * 2 + [0.5 * a[5]]) * 1.05
    pts = a[:3] + (2.0 * rng.random((n, 3)) - 1.0) * half
    inside = points_in_boxes(pts, np.stack([a, b]))
    frac = (inside[0] & inside[1]).mean()
    region = float(np.prod(2.0 * half))
    assert inside[0].mean() * region == pytest.approx(np.prod(a[3:6]), rel=0.01)  # the sampler is fair
    exact = bev_overlap_area(a, b)[0, 0] * height_overlap(a, b)
    assert frac * region == pytest.approx(exact, abs=5 * math.sqrt(frac * (1 - frac) / n) * region)
    union = np.prod(a[3:6]) + np.prod(b[3:6]) - exact
    assert iou_3d(a, b)[0, 0] == pytest.approx(exact / union, rel=1e-12)


def test_identical_boxes_differing_by_pi_and_rotated_copies():
    a = np.array([[3.0, -2.0, 0.5, 4.2, 1.8, 1.6, 0.7]])
    b = a.copy()
    b[0, 6] -= math.pi
    assert bev_iou(a, b)[0, 0] == pytest.approx(1.0, abs=1e-12)
    sq = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    rot = sq.copy()
    rot[0, 6] = math.pi / 4  # octagon overlap: 8 (sqrt 2 - 1) of a 2 x 2 square
    area = 8 * (math.sqrt(2) - 1)
    assert bev_overlap_area(sq, rot)[0, 0] == pytest.approx(area, rel=1e-12)
    assert iou_3d(sq, rot)[0, 0] == pytest.approx(area / (8 - area), rel=1e-12)


def test_empty_inputs_and_bad_values():
    assert bev_iou(np.zeros((0, 7)), np.zeros((3, 7))).shape == (0, 3)
    assert iou_3d(np.zeros((2, 7)), np.zeros((0, 7))).shape == (2, 0)
    assert bev_iou_paired(np.zeros((0, 7)), np.zeros((0, 7))).shape == (0,)
    with pytest.raises(DataError, match="NaN"):
        bev_iou(np.array([[0, 0, 0, 1, 1, np.nan, 0]]), np.zeros((1, 7)))
    with pytest.raises(DataError, match="negative"):
        iou_3d(np.array([[0, 0, 0, -1, 1, 1, 0]]), np.zeros((1, 7)))
    with pytest.raises(DataError, match=r"\(N, 7\)"):
        bev_iou(np.zeros((2, 5)), np.zeros((1, 7)))
    with pytest.raises(DataError, match="equal counts"):
        iou_3d_paired(np.zeros((2, 7)), np.zeros((3, 7)))


# ---------------------------------------------------------------------------- image boxes

rect = st.tuples(st.floats(0, 100), st.floats(0, 100), st.one_of(st.just(0.0), st.floats(0, 60)),
                 st.one_of(st.just(0.0), st.floats(0, 60))).map(lambda t: [t[0], t[1], t[0] + t[2], t[1] + t[3]])
rects = st.lists(rect, max_size=8).map(lambda r: np.array(r, dtype=np.float64).reshape(-1, 4))


@settings(max_examples=80, deadline=None)
@given(rects, rects)
def test_iou_2d_matches_shapely(a, b):
    m = iou_2d(a, b)
    assert m.shape == (a.shape[0], b.shape[0])
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            pa, pb = shapely_rect(*a[i]), shapely_rect(*b[j])
            inter = pa.intersection(pb).area
            union = pa.area + pb.area - inter
            assert m[i, j] == pytest.approx(inter / union if union > 0 else 0.0, abs=1e-12)
    if a.shape[0] == b.shape[0]:
        np.testing.assert_allclose(iou_2d_paired(a, b), np.diag(m))


def test_iou_2d_rejects_inverted_and_nonfinite():
    with pytest.raises(DataError, match="x2 < x1"):
        iou_2d(np.array([[10.0, 0.0, 5.0, 5.0]]), np.zeros((1, 4)))
    with pytest.raises(DataError, match="NaN"):
        iou_2d(np.array([[0.0, 0.0, np.inf, 5.0]]), np.zeros((1, 4)))


# ---------------------------------------------------------------------------- polygon primitives

convex = st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=3, max_size=10).map(
    lambda p: MultiPoint(p).convex_hull)


@settings(max_examples=80, deadline=None)
@given(st.lists(convex, min_size=1, max_size=5), st.floats(-3, 3), st.sampled_from([1.0, -1.0]),
       st.sampled_from([0, 1]))
def test_clip_polygons_matches_shapely_half_plane(hulls, limit, sign, axis):
    hulls = [h for h in hulls if isinstance(h, Polygon)]
    if not hulls:
        return
    verts = [np.array(h.exterior.coords)[:-1] for h in hulls]
    v = max(len(p) for p in verts)
    poly = np.zeros((len(verts), v, 2))
    for k, p in enumerate(verts):
        poly[k, : len(p)] = p
    count = np.array([len(p) for p in verts])
    clipped, new_count = clip_polygons(poly, count, axis, limit, sign)
    big = 100.0
    lo, hi = (-big, limit) if sign > 0 else (-limit, big)
    half = shapely_rect(lo, -big, hi, big) if axis == 0 else shapely_rect(-big, lo, big, hi)
    expected = [h.intersection(half).area for h in hulls]
    np.testing.assert_allclose(polygon_areas(clipped, new_count), expected, atol=1e-9)
    assert np.all(new_count <= count + 1)
    for k in range(len(verts)):
        pts = clipped[k, : new_count[k]]
        assert np.all(sign * pts[:, axis] <= limit + 1e-12)


def test_footprint_helper_matches_library_corners():
    # guards the reference itself: the shapely footprint must be the documented CCW rectangle
    b = np.array([1.0, 2.0, 0.0, 4.0, 2.0, 1.0, 0.5])
    assert footprint(b).area == pytest.approx(8.0)
    assert footprint(b).exterior.is_ccw
