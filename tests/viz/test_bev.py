"""BEV renderer: boxes colour the pixels the view mapping predicts, and nothing far away."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from labelfactory.errors import DataError
from labelfactory.viz.bev import BevView, render_bev
from labelfactory.viz.colors import BACKGROUND_RGB, rgb_to_bgr, source_bgr

RANGE, PPM = 30.0, 8.0
VIEW = BevView(RANGE, PPM)
BG = np.array(rgb_to_bgr(BACKGROUND_RGB))


def _pixel(img: np.ndarray, x: float, y: float) -> np.ndarray:
    u, v = VIEW.to_pixel_int(np.array([x, y]))
    return img[v, u]


def _render(tmp_path, gt=None, gt_cls=None, lab=None, lab_cls=None, src=None, points=None):
    out = render_bev(points, gt, gt_cls, lab, lab_cls, src, tmp_path / "bev.png", range_m=RANGE, px_per_m=PPM)
    img = cv2.imread(str(out))
    assert img is not None and img.shape == (VIEW.top + VIEW.side_px, VIEW.side_px, 3)
    return img


def test_view_is_a_true_top_view():
    o = VIEW.to_pixel(np.zeros(2))
    ahead = VIEW.to_pixel(np.array([10.0, 0.0]))
    left = VIEW.to_pixel(np.array([0.0, 10.0]))
    assert ahead[1] == pytest.approx(o[1] - 10 * PPM) and ahead[0] == pytest.approx(o[0])  # +x is up
    assert left[0] == pytest.approx(o[0] - 10 * PPM) and left[1] == pytest.approx(o[1])  # +y is left
    assert o[0] == pytest.approx(RANGE * PPM) and o[1] == pytest.approx(VIEW.top + RANGE * PPM)


def test_gt_box_colours_its_outline_and_nothing_far_away(tmp_path):
    gt = np.array([[15.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    img = _render(tmp_path, gt, ["car"])
    green = np.array(source_bgr("gt"))
    # Middle of both long sides (y = +-1 m) and of the rear face (x = 13 m).
    for x, y in [(14.5, 1.0), (15.5, 1.0), (14.5, -1.0), (15.5, -1.0), (13.0, 0.5), (13.0, -0.5)]:
        np.testing.assert_array_equal(_pixel(img, x, y), green, err_msg=f"outline pixel at ({x}, {y})")
    # Heading tick from the centre to the front face along +x.
    np.testing.assert_array_equal(_pixel(img, 16.0, 0.0), green)
    # Interior off the tick, and the mirror positions (behind / beside the ego), stay background.
    for x, y in [(14.0, 0.5), (-15.0, 1.0), (-15.0, -1.0), (0.0, 15.0), (0.0, -15.0)]:
        np.testing.assert_array_equal(_pixel(img, x, y), BG, err_msg=f"pixel at ({x}, {y}) should be empty")
    map_rows = np.all(img == green, axis=-1)[VIEW.top :]  # below the legend, which has a GT swatch
    assert not map_rows[:, : VIEW.side_px // 4].any(), "GT colour far left of the box"


def test_yaw_rotates_the_footprint_counter_clockwise(tmp_path):
    # yaw = +90 deg: length along +y, so the long sides are at x = 15 +- 1.
    gt = np.array([[15.0, 0.0, 0.0, 4.0, 2.0, 1.5, np.pi / 2]])
    img = _render(tmp_path, gt, ["car"])
    green = np.array(source_bgr("gt"))
    np.testing.assert_array_equal(_pixel(img, 16.0, 1.5), green)
    np.testing.assert_array_equal(_pixel(img, 14.0, -1.5), green)
    np.testing.assert_array_equal(_pixel(img, 15.0, 1.0), green)  # heading tick points to +y
    np.testing.assert_array_equal(_pixel(img, 15.0, -1.0), BG)
    np.testing.assert_array_equal(_pixel(img, 13.0, 0.5), BG)  # where an unrotated rear face would be


def test_label_sources_get_their_own_colours(tmp_path):
    lab = np.array([[0.0, 20.0, 0.0, 2.0, 2.0, 1.5, 0.0], [0.0, -20.0, 0.0, 2.0, 2.0, 1.5, 0.0]])
    img = _render(tmp_path, None, None, lab, ["truck", "bus"], ["gbs:fnp", "student"])
    np.testing.assert_array_equal(_pixel(img, -1.0, 20.5), source_bgr("gbs"))
    np.testing.assert_array_equal(_pixel(img, -1.0, -20.5), source_bgr("student"))
    assert source_bgr("gbs") != source_bgr("student") != source_bgr("gt")


def test_points_are_drawn_inside_the_range_only(tmp_path):
    pts = np.array([[10.0, -10.0, 0.0, 1.0], [500.0, 0.0, 0.0, 1.0]], dtype=np.float32)
    img = _render(tmp_path, points=pts)
    assert np.all(_pixel(img, 10.0, -10.0) < 230)  # a grey dot on white


def test_bad_input_names_the_output_file(tmp_path):
    with pytest.raises(DataError, match="bev.png"):
        render_bev(None, np.zeros((2, 7)), ["car"], None, None, None, tmp_path / "bev.png")
    with pytest.raises(DataError, match="sources"):
        render_bev(None, None, None, np.zeros((1, 7)), ["car"], [], tmp_path / "bev.png")
    with pytest.raises(DataError, match="NaN"):
        render_bev(None, np.full((1, 7), np.nan), ["car"], None, None, None, tmp_path / "bev.png")
