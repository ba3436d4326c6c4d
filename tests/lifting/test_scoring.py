"""Evidence terms: projected rectangles, the visibility model and L-shape orientation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from labelfactory.geometry.projection import box_to_image_rect
from labelfactory.lifting.gbs_default import lshape_yaw
from labelfactory.lifting.scoring import inside, projected_rects, visibility_gain


def test_projected_rects_equal_the_exact_clipping(camera):
    rng = np.random.default_rng(3)
    n = 400
    boxes = np.column_stack([
        rng.uniform(-5, 40, n), rng.uniform(-25, 25, n), rng.uniform(-2, 1, n),
        rng.uniform(0.3, 12, n), rng.uniform(0.3, 4, n), rng.uniform(0.5, 4, n), rng.uniform(-np.pi, np.pi, n),
    ])  # many cut by the image border, some behind or crossing the camera plane
    rects, valid = projected_rects(boxes, camera)
    ref, ref_valid = box_to_image_rect(boxes, camera.K, camera.lidar2cam, camera.width, camera.height)
    np.testing.assert_array_equal(valid, ref_valid)
    np.testing.assert_allclose(rects, ref, atol=1e-6)
    assert 0 < valid.sum() < n


BOX = np.array([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])  # faces x = 9 (towards the sensor) and 11


@pytest.mark.parametrize(
    "point, expected",
    [
        ([9.2, 0.0, 0.0], 1.0),      # on the visible surface, 0.2 m inside (the expected offset)
        ([9.1, 0.5, 0.0], 1.0),      # 0.1 m inside: within the band (0.5 x 0.2 m)
        ([9.0, 0.5, 0.0], 0.5),      # on the face: 0.1 m outside the band, half credit
        ([10.9, 0.0, 0.0], -0.5),    # deep inside: the box sticks out in front (floor)
        ([13.0, 0.0, 0.0], -0.5),    # behind the box, seen through it
        ([6.0, 0.0, 0.0], -0.25),    # in front, on a ray that continues into the box: occluder
        ([10.0, 5.0, 0.0], 0.0),     # beside the box: unrelated
    ],
)
def test_visibility_gain_cases(point, expected):
    gain, surface = visibility_gain(np.array([point]), BOX, sigma=0.2, offset=0.2, floor=0.5,
                                    through_weight=0.5, occluder_weight=0.25, band=0.5)
    assert gain[0, 0] == pytest.approx(expected)
    assert surface[0, 0] == (expected > 0)


def test_visibility_gain_per_box_point_sets():
    pts = np.array([[[9.2, 0.0, 0.0]], [[13.0, 0.0, 0.0]]])
    boxes = np.repeat(BOX, 2, axis=0)
    gain, _ = visibility_gain(pts, boxes, sigma=0.2, offset=0.2, floor=0.5, through_weight=0.5, band=0.5)
    np.testing.assert_allclose(gain[:, 0], [1.0, -0.5])


def test_inside_margin():
    pts = np.array([[10.0, 0.0, 0.0], [11.1, 0.0, 0.0], [12.0, 0.0, 0.0]])
    assert inside(pts, BOX, margin=0.15).tolist() == [[True, True, False]]


def test_lshape_yaw_resolves_the_minimum_area_ambiguity():
    yaw = 0.4
    c, s = np.cos(yaw), np.sin(yaw)
    along = np.linspace(-2.25, 2.1, 40)
    across = np.linspace(-0.92, 0.92, 20)
    local = np.concatenate([np.column_stack([along, np.full_like(along, 0.92)]),
                            np.column_stack([np.full_like(across, -2.25), across])])
    xy = local @ np.array([[c, s], [-s, c]]) + [15.0, 2.0]
    est = lshape_yaw(xy)
    assert min(abs(est - yaw), abs(est - yaw + np.pi / 2), abs(est - yaw - np.pi / 2)) < np.deg2rad(2)
    # the minimum-area rectangle of an L is ambiguous (here it aligns with the hypotenuse)
    mar = np.deg2rad(cv2.minAreaRect(xy.astype(np.float32))[2]) % (np.pi / 2)
    assert min(abs(mar - yaw), abs(mar - yaw + np.pi / 2)) > np.deg2rad(10)


def test_projected_rects_of_several_cameras_in_one_call():
    from labelfactory.lifting.scoring import CameraStack, projected_rects_multi
    from tests.lifting.scene import forward_camera

    cams = [forward_camera("A", yaw=0.0), forward_camera("B", yaw=1.0, width=800, height=450, f=500.0)]
    rng = np.random.default_rng(5)
    boxes = np.column_stack([rng.uniform(-2, 40, 300), rng.uniform(-25, 25, 300), rng.uniform(-2, 1, 300),
                             rng.uniform(0.3, 12, 300), rng.uniform(0.3, 4, 300), rng.uniform(0.5, 4, 300),
                             rng.uniform(-np.pi, np.pi, 300)])
    which = rng.integers(0, 2, 300)
    rects, valid = projected_rects_multi(boxes, CameraStack.of(cams), which)
    for c, cam in enumerate(cams):
        ref, ref_valid = projected_rects(boxes[which == c], cam)
        np.testing.assert_array_equal(valid[which == c], ref_valid)
        np.testing.assert_allclose(rects[which == c], ref, atol=1e-6)
    # the cheap rectangle contains the exact one
    loose, loose_valid = projected_rects_multi(boxes, CameraStack.of(cams), which, exact=False)
    ok = valid & loose_valid
    assert np.all(loose[ok, :2] <= rects[ok, :2] + 1e-6) and np.all(loose[ok, 2:] >= rects[ok, 2:] - 1e-6)


def test_visibility_gain_per_box_parameters_and_float32():
    from labelfactory.lifting.scoring import visibility_gain_xyz

    rng = np.random.default_rng(6)
    boxes = np.column_stack([rng.uniform(5, 30, 50), rng.uniform(-8, 8, 50), rng.uniform(-1.5, 0.5, 50),
                             rng.uniform(0.5, 6, 50), rng.uniform(0.5, 2.5, 50), rng.uniform(0.8, 3, 50),
                             rng.uniform(-np.pi, np.pi, 50)])
    pts = boxes[None, :, :3] + rng.normal(0, 1.0, (40, 50, 3)) * boxes[None, :, 3:6]  # points-major (P, M, 3)
    px, py, pz = (np.ascontiguousarray(pts[..., a]) for a in range(3))
    occluder = np.where(np.arange(50) % 2 == 0, 0.5, 0.0)
    band = np.where(np.arange(50) % 3 == 0, 0.5, 0.0)
    mixed = visibility_gain_xyz(px, py, pz, boxes, 0.2, 0.2, 0.5, 0.5, occluder, band)
    for k in range(50):
        alone, _ = visibility_gain(pts[:, k], boxes[k : k + 1], sigma=0.2, offset=0.2, floor=0.5, through_weight=0.5,
                                   occluder_weight=float(occluder[k]), band=float(band[k]))
        np.testing.assert_allclose(mixed[:, k], alone[0], atol=1e-12)
    planes32 = (a.astype(np.float32) for a in (px, py, pz))
    single = visibility_gain_xyz(*planes32, boxes, 0.2, 0.2, 0.5, 0.5, occluder, band)
    assert single.dtype == np.float32
    np.testing.assert_allclose(single, mixed, atol=1e-3)
