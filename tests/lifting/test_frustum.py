"""Camera geometry of the lifting package: projection round trips, frustums, camera views."""

from __future__ import annotations

import numpy as np

from labelfactory.geometry.boxes import box_corners
from labelfactory.geometry.projection import project_points
from labelfactory.lifting.frustum import (
    box_corners_elementwise,
    camera_centre,
    camera_view,
    frustum_corners,
    lidar_to_pixels,
    pixel_rays,
    pixels_to_lidar,
)


def test_pixels_round_trip(camera):
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(2, 60, 50), rng.uniform(-10, 10, 50), rng.uniform(-2, 2, 50)])
    uv, depth = lidar_to_pixels(pts, camera)
    ref_uv, ref_depth = project_points(pts, camera.K, camera.lidar2cam)
    np.testing.assert_allclose(uv, ref_uv, atol=1e-9)
    np.testing.assert_allclose(depth, ref_depth, atol=1e-12)
    np.testing.assert_allclose(pixels_to_lidar(uv, depth, camera), pts, atol=1e-9)


def test_pixel_rays_pass_through_the_points(camera):
    pts = np.array([[10.0, 1.0, -1.0], [30.0, -5.0, 0.5]])
    uv, depth = lidar_to_pixels(pts, camera)
    np.testing.assert_allclose(camera_centre(camera)[None] + depth[:, None] * pixel_rays(uv, camera), pts, atol=1e-9)


def test_corners_match_the_box_convention():
    boxes = np.random.default_rng(1).uniform(0.5, 5.0, (20, 7))
    np.testing.assert_array_equal(box_corners_elementwise(boxes), box_corners(boxes))


def test_frustum_corners_project_onto_the_rect(camera):
    rect = np.array([500.0, 300.0, 700.0, 420.0])
    corners = frustum_corners(rect, 5.0, 20.0, camera_view(np.zeros((1, 3)), camera))
    uv, depth = lidar_to_pixels(corners, camera)
    np.testing.assert_allclose(depth, [5.0] * 4 + [20.0] * 4, atol=1e-9)
    np.testing.assert_allclose(uv.min(axis=0), rect[:2], atol=1e-6)
    np.testing.assert_allclose(uv.max(axis=0), rect[2:], atol=1e-6)


def test_camera_view_keeps_in_image_points_in_front(camera):
    pts = np.array([[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [10.0, 100.0, 0.0], [0.05, 0.0, 0.3]])
    view = camera_view(pts, camera, min_depth=0.5)
    assert view.index.tolist() == [0]
    assert view.in_rect(np.array([0.0, 0.0, 1280.0, 720.0])).tolist() == [True]
    assert view.in_rect(np.array([0.0, 0.0, 10.0, 10.0])).tolist() == [False]


def test_camera_view_from_shared_columns_is_bit_identical(camera):
    from labelfactory.lifting.frustum import point_columns

    pts = np.random.default_rng(2).uniform([-5, -30, -3], [60, 30, 3], (2000, 3))
    plain = camera_view(pts, camera, min_depth=1.0)
    shared = camera_view(pts, camera, min_depth=1.0, columns=point_columns(pts))
    np.testing.assert_array_equal(plain.index, shared.index)
    np.testing.assert_array_equal(plain.uv, shared.uv)
    np.testing.assert_array_equal(plain.depth, shared.depth)
    uv, depth = lidar_to_pixels(pts[plain.index], camera)  # the element-wise reference
    np.testing.assert_array_equal(uv, plain.uv)
    np.testing.assert_array_equal(depth, plain.depth)
