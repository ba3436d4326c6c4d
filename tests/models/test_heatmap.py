"""Heatmap conventions against the reference values of docs/heads.md ("Centre heatmaps")."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from labelfactory.classes import CLASS_INDEX, NUSCENES_MEAN_SIZES
from labelfactory.models.grid import BEVGrid
from labelfactory.models.heatmap import (
    build_center_targets,
    draw_gaussian,
    gather_cells,
    gaussian_kernel,
    gaussian_radius,
    heatmap_focal_loss,
    heatmap_radius,
    topk_peaks,
)

CELL = 0.6  # voxel 0.075 m x stride 8


@pytest.mark.parametrize(
    "name, radius_float, radius_int",
    [
        ("car", 2.114, 2), ("truck", 2.884, 2), ("bus", 3.751, 3),
        ("pedestrian", 0.504, 2), ("traffic_cone", 0.296, 2), ("barrier", 0.728, 2),
    ],
)
def test_gaussian_radius_reference_values(name, radius_float, radius_int):
    l, w, _ = NUSCENES_MEAN_SIZES[name]
    assert gaussian_radius(l / CELL, w / CELL, 0.1) == pytest.approx(radius_float, abs=1e-3)
    assert int(heatmap_radius(l / CELL, w / CELL, 0.1, 2)) == radius_int


def test_gaussian_radius_vectorised_and_symmetric():
    h, w = np.array([7.717, 17.5]), np.array([3.283, 4.9])
    assert np.allclose(gaussian_radius(h, w), gaussian_radius(w, h))
    assert gaussian_radius(h, w).shape == (2,)


def test_kernel_values():
    k = gaussian_kernel(2)
    assert k.shape == (5, 5)
    np.testing.assert_allclose(k[2], [0.0561, 0.4868, 1.0, 0.4868, 0.0561], atol=1e-4)
    assert k[2, 2] == 1.0 and np.allclose(k, k.T)


def test_draw_gaussian_max_splat_and_border_crop():
    hm = np.zeros((6, 8), np.float32)
    draw_gaussian(hm, (0, 0), 2)  # corner: cropped
    assert hm[0, 0] == 1.0
    np.testing.assert_allclose(hm[0, :3], gaussian_kernel(2)[2, 2:], atol=1e-7)
    assert hm[3:, :].max() == 0 and hm[:, 3:].max() == 0
    draw_gaussian(hm, (1, 0), 2)  # overlapping splat: element-wise max, never a sum
    assert hm.max() == 1.0 and hm[0, 0] == 1.0 and hm[0, 1] == 1.0 and hm[0, 2] == pytest.approx(0.4868, abs=1e-4)


def test_center_targets_encoding():
    grid = BEVGrid.tiny()  # cells of 0.8 m from -12.8
    boxes = np.array([[1.0, -2.0, -0.9, 4.5, 1.9, 1.6, 0.3], [50.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    labels = np.array([CLASS_INDEX["car"], CLASS_INDEX["bus"]])
    t = build_center_targets(boxes, labels, grid, 10, velocity=np.array([[1.0, np.nan], [0, 0]]), with_velocity=True)
    assert t.keep.tolist() == [True, False]  # the second box lies outside the grid
    cx, cy = (1.0 + 12.8) / 0.8, (-2.0 + 12.8) / 0.8  # 17.25, 13.5
    assert t.ind.tolist() == [13 * 32 + 17]
    assert t.heatmap[CLASS_INDEX["car"], 13, 17] == 1.0 and t.heatmap.sum() > 1
    assert t.heatmap[CLASS_INDEX["bus"]].max() == 0
    code = t.box_code[0].double().numpy()
    expected = [cx - 17, cy - 13, -0.9, math.log(4.5), math.log(1.9), math.log(1.6), math.sin(0.3), math.cos(0.3)]
    np.testing.assert_allclose(code[:8], expected, atol=1e-6)
    assert code[8] == pytest.approx(1.0)
    assert t.code_mask[0].tolist() == [1.0] * 9 + [0.0]  # NaN velocity is not supervised


def test_center_targets_reject_bad_boxes():
    with pytest.raises(ValueError):
        build_center_targets(np.array([[0, 0, 0, 0.0, 1, 1, 0]]), np.array([0]), BEVGrid.tiny(), 10)


def test_focal_loss_hand_values():
    logits = torch.zeros(1, 1, 1, 2)  # p = 0.5 in both cells
    target = torch.tensor([[[[1.0, 0.5]]]])
    pos = -(0.5**2) * math.log(0.5)
    neg = -(0.5**4) * (0.5**2) * math.log(0.5)
    assert float(heatmap_focal_loss(logits, target)) == pytest.approx(pos + neg, rel=1e-6)
    # No positives: the negative term is not normalised; a class weight scales its channel.
    t0 = torch.zeros(1, 2, 1, 1)
    l0 = torch.tensor([0.0, 2.0]).view(1, 2, 1, 1)
    p1 = 1 / (1 + math.exp(-2.0))
    expected = -(0.25 * math.log(0.5) + 0.3 * p1**2 * math.log(1 - p1))
    assert float(heatmap_focal_loss(l0, t0, torch.tensor([1.0, 0.3]))) == pytest.approx(expected, rel=1e-6)


def test_focal_loss_clamps_extreme_logits():
    loss = heatmap_focal_loss(torch.tensor([[[[-100.0]]]]), torch.ones(1, 1, 1, 1))
    assert float(loss) == pytest.approx(-((1 - 1e-4) ** 2) * math.log(1e-4), rel=1e-5)


def test_topk_peaks_suppresses_non_maxima():
    probs = torch.zeros(1, 2, 5, 5)
    probs[0, 0, 1, 1] = 0.9
    probs[0, 0, 1, 2] = 0.8  # neighbour of a higher peak: suppressed by the 3x3 max-pool
    probs[0, 1, 3, 4] = 0.7
    probs[0, 1, 0, 4] = 0.5
    peaks = topk_peaks(probs, 3)
    assert peaks.scores[0].tolist() == pytest.approx([0.9, 0.7, 0.5])
    assert peaks.labels[0].tolist() == [0, 1, 1]
    assert peaks.iy[0].tolist() == [1, 3, 0] and peaks.ix[0].tolist() == [1, 4, 4]
    no_nms = topk_peaks(probs, 2, kernel=1)
    assert no_nms.scores[0].tolist() == pytest.approx([0.9, 0.8])
    assert topk_peaks(probs, 1000).scores.shape == (1, 50)  # capped at C*H*W
    feat = torch.arange(2 * 25, dtype=torch.float32).view(1, 2, 5, 5)
    assert gather_cells(feat, peaks.iy, peaks.ix)[0, 1].tolist() == [19.0, 44.0]
