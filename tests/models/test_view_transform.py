"""Simple-BEV lifting on hand-built camera geometry."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labelfactory.models.grid import BEVGrid
from labelfactory.models.view_transform import lift_heights, lift_to_bev, project_to_cameras
from tests.models.toy import look_at_lidar2cam

GRID = BEVGrid.tiny()  # cell centres at -12.4, -11.6, ..., 12.4
W_IMG, H_IMG, F = 64, 32, 32.0
K = torch.tensor([[F, 0, (W_IMG - 1) / 2], [0, F, (H_IMG - 1) / 2], [0, 0, 1]])


def cell(x: float, y: float) -> tuple[int, int]:
    cx, cy = np.floor(GRID.world_to_cell(np.array([x, y]))).astype(int)
    return int(cy), int(cx)


def lift(features, yaws, valid=None, heights=None):
    n = len(yaws)
    extr = torch.stack([torch.from_numpy(look_at_lidar2cam(y)).float() for y in yaws])[None]
    valid = torch.ones(1, n, dtype=torch.bool) if valid is None else torch.tensor([valid])
    heights = torch.tensor([-1.0, 0.0, 1.0]) if heights is None else heights
    return lift_to_bev(features, K.expand(1, n, 3, 3), extr, valid, (W_IMG, H_IMG), GRID, heights)


def test_forward_camera_writes_the_cells_it_sees():
    # Feature = the pixel column u (a ramp): a BEV cell must receive the u it projects to.
    ramp = torch.arange(W_IMG, dtype=torch.float32).expand(H_IMG, W_IMG)
    bev, coverage = lift(ramp.view(1, 1, 1, H_IMG, W_IMG), [0.0])
    assert bev.shape == (1, 3, 32, 32) and coverage.shape == (1, 1, 32, 32)
    x, y = 10.0, 0.4  # a cell centre straight ahead, slightly left (+y) of the optical axis
    u = F * (-y) / x + (W_IMG - 1) / 2  # camera x points to lidar -y
    iy, ix = cell(x, y)
    assert bev[0, :, iy, ix].tolist() == pytest.approx([u] * 3, abs=1e-4)
    assert coverage[0, 0, iy, ix] == 1.0
    # Behind the camera and outside its field of view: nothing is written.
    assert bev[0, :, cell(-10.0, 0.4)[0], cell(-10.0, 0.4)[1]].abs().sum() == 0
    assert coverage[0, 0, cell(1.2, 10.0)[0], cell(1.2, 10.0)[1]] == 0


def test_height_selects_image_row():
    # Feature = the pixel row v: higher sample heights land on rows further up the image.
    rows = torch.arange(H_IMG, dtype=torch.float32)[:, None].expand(H_IMG, W_IMG)
    bev, _ = lift(rows.reshape(1, 1, 1, H_IMG, W_IMG), [0.0])
    iy, ix = cell(10.0, 0.4)
    expected = [F * (-z) / 10.0 + (H_IMG - 1) / 2 for z in (-1.0, 0.0, 1.0)]
    assert bev[0, :, iy, ix].tolist() == pytest.approx(expected, abs=1e-4)


def test_mean_over_valid_cameras_and_padding_is_ignored():
    # Cameras at headings 0 and 60 degrees (90 degree field of view) with constant features 2 and 6.
    feats = torch.stack([torch.full((1, H_IMG, W_IMG), 2.0), torch.full((1, H_IMG, W_IMG), 6.0)])[None]
    yaws = [0.0, np.pi / 3]
    bev, _ = lift(feats, yaws)
    only0 = bev[0, 1][cell(10.0, -4.4)]  # heading -24 degrees
    both = bev[0, 1][cell(8.4, 4.4)]  # heading 28 degrees
    only1 = bev[0, 1][cell(0.4, 10.0)]  # heading 88 degrees
    assert (float(only0), float(both), float(only1)) == pytest.approx((2.0, 4.0, 6.0))
    padded, _ = lift(feats, yaws, valid=[True, False])
    assert float(padded[0, 1][cell(8.4, 4.4)]) == pytest.approx(2.0)
    assert float(padded[0, 1][cell(0.4, 10.0)]) == 0.0


def test_image_edges_are_not_attenuated():
    # A point on the edge of the field of view samples the edge pixel, not a blend with zero padding.
    feats = torch.full((1, 1, 1, H_IMG, W_IMG), 3.0)
    bev, _ = lift(feats, [0.0])
    assert float(bev[0, 1][cell(8.4, 8.4)]) == pytest.approx(3.0)  # exactly 45 degrees off-axis


def test_projection_validity_and_heights():
    pts = torch.tensor([[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [0.05, 0.0, 0.0], [10.0, 30.0, 0.0]])
    extr = torch.from_numpy(look_at_lidar2cam(0.0)).float().view(1, 1, 4, 4)
    grid, valid = project_to_cameras(pts, K.view(1, 1, 3, 3), extr, (W_IMG, H_IMG))
    assert valid[0, 0].tolist() == [True, False, False, False]
    assert grid[0, 0, 0].tolist() == pytest.approx([0.0, 0.0], abs=1e-6)  # the optical axis hits the image centre
    assert lift_heights(GRID, 4).tolist() == pytest.approx([-4.0, -2.0, 0.0, 2.0])


def test_bilinear_gather_equals_grid_sample():
    from labelfactory.models.view_transform import bilinear_gather

    torch.manual_seed(0)
    feats = torch.randn(3, 4, 5, 7, dtype=torch.float64)
    grid = torch.rand(50, 2, dtype=torch.float64) * 2.2 - 1.1  # some samples beyond the border
    image = torch.randint(0, 3, (50,))
    ref = torch.nn.functional.grid_sample(
        feats[image], grid.view(50, 1, 1, 2), mode="bilinear", padding_mode="border", align_corners=False
    ).view(50, 4)
    torch.testing.assert_close(bilinear_gather(feats, image, grid), ref)
