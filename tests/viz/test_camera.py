"""Camera renderer: a box in front colours the predicted pixels; a box behind draws nothing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from labelfactory.data.frame import Camera, Frame
from labelfactory.errors import DataError
from labelfactory.viz.camera import CAMERA_HEADER_PX, clip_segments_near, project_wireframes, render_cameras
from labelfactory.viz.colors import source_bgr

W, H = 100, 80
K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
# lidar x forward, y left, z up -> OpenCV camera x right, y down, z forward.
LIDAR2CAM = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


def _frame(tmp_path, size=(H, W)) -> Frame:
    img_path = tmp_path / "cam.png"
    cv2.imwrite(str(img_path), np.zeros((*size, 3), np.uint8))
    cam = Camera("CAM_TEST", str(img_path), K, LIDAR2CAM, W, H)
    return Frame("f0", "s0", 0, str(tmp_path / "none.bin"), "kitti_bin", (cam,))


def _render(tmp_path, boxes, sources):
    frame = _frame(tmp_path)
    (png,) = render_cameras(frame, boxes, ["car"] * len(boxes), sources, tmp_path / "out")
    img = cv2.imread(str(png))
    assert img.shape == (CAMERA_HEADER_PX + H, W, 3)
    return img[CAMERA_HEADER_PX:]


def test_box_in_front_colours_its_projected_edges(tmp_path):
    # 2 m cube 10 m ahead: its near face (x = 9 m) spans u, v = 50 +- 11.1, 40 +- 11.1.
    img = _render(tmp_path, np.array([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]]), ["local"])
    color = np.array(source_bgr("local"))
    hit = np.all(img == color, axis=-1)
    near = 100.0 / 9.0
    for u, v in [(50, 40 - near), (50, 40 + near), (50 - near, 40), (50 + near, 40)]:
        r, c = int(round(v)), int(round(u))
        assert hit[r - 1 : r + 2, c - 1 : c + 2].any(), f"edge pixel ({c}, {r}) not drawn"
    assert hit[40, 50], "front-face cross passes through the principal point"
    # Nothing outside the box (the class name sits just above it, below row 12).
    assert not hit[:12].any() and not hit[-15:].any() and not hit[:, :30].any() and not hit[:, -30:].any()


def test_box_behind_the_camera_draws_nothing(tmp_path):
    img = _render(tmp_path, np.array([[-10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]]), ["gbs"])
    assert not img.any()


def test_box_straddling_the_camera_is_clipped_at_the_near_plane(tmp_path):
    box = np.array([[0.5, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0]])  # x from -1.5 to 2.5 m
    ua, ub, keep = project_wireframes(box, K, LIDAR2CAM, W, H)
    assert keep.any() and not keep.all()
    assert np.all(np.isfinite(ua[keep])) and np.all((ua[keep] >= 0) & (ua[keep] <= W - 1))
    assert np.all((ub[keep] >= 0) & (ub[keep] <= H - 1 + (W - H)))
    img = _render(tmp_path, box, ["gbs"])
    assert np.all(img == np.array(source_bgr("gbs")), axis=-1).any()


def test_clip_segments_near_cuts_at_min_depth():
    a = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -2.0], [1.0, 0.0, 2.0]])
    b = np.array([[2.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 4.0]])
    ca, cb, keep = clip_segments_near(a, b, min_depth=0.5)
    np.testing.assert_array_equal(keep, [True, False, True])
    np.testing.assert_allclose(ca[0], [1.5, 0.0, 0.5])
    np.testing.assert_allclose(cb[0], b[0])
    np.testing.assert_allclose(ca[2], a[2])


def test_missing_or_resized_image_names_the_file(tmp_path):
    frame = _frame(tmp_path, size=(H // 2, W // 2))
    with pytest.raises(DataError, match="cam.png"):
        render_cameras(frame, None, None, None, tmp_path / "out")
    (tmp_path / "cam.png").unlink()
    with pytest.raises(DataError, match="missing"):
        render_cameras(frame, None, None, None, tmp_path / "out")
