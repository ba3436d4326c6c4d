"""Projection properties: hand-computed pinhole, round trips, and exact image-clipped 2D boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import MultiPoint, box as shapely_rect

from labelfactory.errors import ConfigError
from labelfactory.geometry.boxes import BOX_EDGES, box_corners, rotation_z, transform_points
from labelfactory.geometry.projection import (
    MIN_DEPTH,
    box_to_image_rect,
    in_front,
    in_image,
    project_points,
    unproject,
)

WIDTH, HEIGHT = 1600, 900
# lidar (x forward, y left, z up) -> OpenCV camera (x right, y down, z forward)
LIDAR_TO_CV = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def camera(f: float, heading: float, t: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A camera looking along lidar heading ``heading`` (rad), mounted at lidar point ``t``."""
    K = np.array([[f, 0.0, WIDTH / 2], [0.0, f, HEIGHT / 2], [0.0, 0.0, 1.0]])
    cam2lidar = np.eye(4)
    cam2lidar[:3, :3] = rotation_z(np.array(heading)) @ LIDAR_TO_CV.T
    cam2lidar[:3, 3] = t
    return K, np.linalg.inv(cam2lidar)


cameras = st.builds(
    camera,
    st.floats(300.0, 1500.0),
    st.floats(-math.pi, math.pi),
    st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.0, 2.0)),
)
lidar_points = st.integers(1, 40).flatmap(
    lambda n: st.lists(st.tuples(*[st.floats(-30.0, 30.0)] * 3), min_size=n, max_size=n)
).map(np.array)
scene_box = st.tuples(
    st.floats(-30.0, 30.0), st.floats(-30.0, 30.0), st.floats(-2.0, 2.0),
    st.floats(0.2, 8.0), st.floats(0.2, 4.0), st.floats(0.2, 4.0), st.floats(-math.pi, math.pi),
).map(np.array)


@settings(max_examples=60, deadline=None)
@given(lidar_points, cameras)
def test_project_points_matches_hand_pinhole(p, cam):
    K, lidar2cam = cam
    uv, depth = project_points(p, K, lidar2cam)
    for k in range(p.shape[0]):
        xc, yc, zc = (lidar2cam @ np.append(p[k], 1.0))[:3]
        assert depth[k] == pytest.approx(zc, abs=1e-9)
        if abs(zc) > 1e-6:
            assert uv[k, 0] == pytest.approx(K[0, 0] * xc / zc + K[0, 2], rel=1e-9, abs=1e-6)
            assert uv[k, 1] == pytest.approx(K[1, 1] * yc / zc + K[1, 2], rel=1e-9, abs=1e-6)
    front = in_front(depth)
    np.testing.assert_array_equal(front, depth > MIN_DEPTH)
    inside = in_image(uv, depth, WIDTH, HEIGHT)
    expected = front & (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT)
    np.testing.assert_array_equal(inside, expected)


@settings(max_examples=60, deadline=None)
@given(lidar_points, cameras)
def test_unproject_inverts_project_in_front(p, cam):
    K, lidar2cam = cam
    uv, depth = project_points(p, K, lidar2cam)
    front = depth > 0.5
    assume(front.any())
    np.testing.assert_allclose(unproject(uv[front], depth[front], K, lidar2cam), p[front], atol=1e-7)


# ---------------------------------------------------------------------------- box_to_image_rect


def reference_rect(b: np.ndarray, K: np.ndarray, lidar2cam: np.ndarray, min_depth: float = MIN_DEPTH):
    """Independent reference (nuScenes-devkit style): near-clip the box's *edges*, project the
    vertices of the clipped solid, take their convex hull, intersect it with the image (shapely)."""
    cam = transform_points(box_corners(b)[0], lidar2cam)
    verts = [c for c in cam if c[2] >= min_depth]
    for i, j in BOX_EDGES:
        a, c = cam[i], cam[j]
        if (a[2] - min_depth) * (c[2] - min_depth) < 0:
            verts.append(a + (min_depth - a[2]) / (c[2] - a[2]) * (c - a))
    if not verts:
        return None
    uvw = np.array(verts) @ K.T
    hull = MultiPoint(uvw[:, :2] / uvw[:, 2:3]).convex_hull
    visible = hull.intersection(shapely_rect(0, 0, WIDTH, HEIGHT))
    if visible.is_empty:
        return None
    x1, y1, x2, y2 = visible.bounds
    return None if x2 <= x1 or y2 <= y1 else np.array([x1, y1, x2, y2])


@settings(max_examples=100, deadline=None)
@given(st.lists(scene_box, min_size=1, max_size=6), cameras)
def test_box_to_image_rect_matches_hull_reference(bs, cam):
    K, lidar2cam = cam
    b = np.array(bs)
    rects, valid = box_to_image_rect(b, K, lidar2cam, WIDTH, HEIGHT)
    assert rects.shape == (b.shape[0], 4) and valid.dtype == bool
    for k in range(b.shape[0]):
        ref = reference_rect(b[k : k + 1], K, lidar2cam)
        if ref is None:
            # reference sees nothing; allow only a sliver that shapely rounded away
            assert not valid[k] or np.prod(rects[k, 2:] - rects[k, :2]) < 1e-6
            continue
        if np.prod(ref[2:] - ref[:2]) < 1e-6:
            continue  # sliver: validity is a rounding question
        assert valid[k]
        np.testing.assert_allclose(rects[k], ref, rtol=1e-7, atol=1e-5)
        assert np.all(rects[k, [0, 2]] >= 0) and np.all(rects[k, [0, 2]] <= WIDTH)
        assert np.all(rects[k, [1, 3]] >= 0) and np.all(rects[k, [1, 3]] <= HEIGHT)
    np.testing.assert_array_equal(rects[~valid], 0.0)


def surface_samples(b: np.ndarray, grid: int) -> np.ndarray:
    """``grid`` x ``grid`` samples on each of the 6 faces of one box (7,), lidar frame (6 g², 3)."""
    s = np.linspace(-0.5, 0.5, grid)
    u, v = [a.ravel() for a in np.meshgrid(s, s)]
    half = np.full_like(u, 0.5)
    local = np.concatenate([np.stack(p, axis=1) for p in (
        (half, u, v), (-half, u, v), (u, half, v), (u, -half, v), (u, v, half), (u, v, -half))])
    local = local * b[3:6]
    return local @ rotation_z(np.array(b[6])).T + b[:3]


@settings(max_examples=40, deadline=None)
@given(scene_box, cameras)
def test_box_fully_in_front_encloses_dense_surface_samples(b, cam):
    K, lidar2cam = cam
    z = transform_points(box_corners(b)[0], lidar2cam)[:, 2]
    assume(z.min() >= 2.0)
    grid = 101
    samples = surface_samples(b, grid)
    uv, depth = project_points(samples, K, lidar2cam)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] <= HEIGHT)
    rect, valid = box_to_image_rect(b, K, lidar2cam, WIDTH, HEIGHT)
    if not inside.any():
        # no sample lands in the image: at most a sub-spacing sliver may be visible
        assert not valid[0] or min(rect[0, 2] - rect[0, 0], rect[0, 3] - rect[0, 1]) < 60.0
        return
    # projected distance between neighbouring samples bounds how far their rect can fall short
    spacing = K[0, 0] * float(np.max(b[3:6])) / (grid - 1) / z.min() * math.sqrt(2)
    sample_rect = np.concatenate([uv[inside].min(axis=0), uv[inside].max(axis=0)])
    assert valid[0]
    r = rect[0]
    assert np.all(sample_rect[:2] >= r[:2] - 1e-6) and np.all(sample_rect[2:] <= r[2:] + 1e-6)
    np.testing.assert_allclose(sample_rect, r, atol=spacing + 1e-6)


@settings(max_examples=40, deadline=None)
@given(scene_box, cameras)
def test_box_entirely_behind_camera_is_invalid(b, cam):
    K, lidar2cam = cam
    z = transform_points(box_corners(b)[0], lidar2cam)[:, 2]
    assume(z.max() < MIN_DEPTH)
    rect, valid = box_to_image_rect(b, K, lidar2cam, WIDTH, HEIGHT)
    assert not valid[0]
    np.testing.assert_array_equal(rect[0], 0.0)


def test_thin_diagonal_box_outside_image_corner_is_invalid():
    # Regression: its projection is a strip along u + v = -10 px that never enters the image,
    # although the bounding box of the strip overlaps the image's top-left corner.
    K = np.array([[100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 1.0]])
    lidar2cam = np.eye(4)  # box given directly in the camera frame; yaw turns it in the image plane
    b = np.array([[-0.5, -0.5, 10.0, 15.0, 0.01, 0.01, -math.pi / 4]])
    rect, valid = box_to_image_rect(b, K, lidar2cam, 100, 100)
    assert not valid[0]
    b[0, :2] = 0.5  # strip along u + v = +10 px: a small visible triangle at the corner
    rect, valid = box_to_image_rect(b, K, lidar2cam, 100, 100)
    assert valid[0]
    np.testing.assert_allclose(rect[0], [0.0, 0.0, 10.0, 10.0], atol=0.1)


def test_box_straddling_the_camera_plane_gives_its_visible_part():
    K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 50.0], [0.0, 0.0, 1.0]])
    lidar2cam = np.eye(4)  # camera frame == box frame; box spans z in [-5, 5] (h along camera z)
    b = np.array([[0.0, 0.0, 0.0, 1.0, 1.0, 10.0, 0.0]])
    rect, valid = box_to_image_rect(b, K, lidar2cam, 100, 100)
    # the visible part is near-clipped at z = 0.1 where it spans x, y in [-0.5, 0.5]: 1000 px wide
    assert valid[0]
    np.testing.assert_allclose(rect[0], [0.0, 0.0, 100.0, 100.0])


def test_box_to_image_rect_empty_and_bad_min_depth():
    K, lidar2cam = camera(1000.0, 0.0, (0.0, 0.0, 1.0))
    rects, valid = box_to_image_rect(np.zeros((0, 7)), K, lidar2cam, WIDTH, HEIGHT)
    assert rects.shape == (0, 4) and valid.shape == (0,)
    with pytest.raises(ConfigError, match="min_depth"):
        box_to_image_rect(np.zeros((1, 7)), K, lidar2cam, WIDTH, HEIGHT, min_depth=0.0)


def test_zero_size_box_in_front_is_invalid_without_warnings():
    K, lidar2cam = camera(1000.0, 0.0, (0.0, 0.0, 1.0))
    with np.errstate(divide="raise", invalid="raise"):
        rects, valid = box_to_image_rect(np.array([[10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3]]), K, lidar2cam, WIDTH, HEIGHT)
    assert not valid[0]
