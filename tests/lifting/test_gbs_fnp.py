"""The FnP-faithful Greedy Box Seeker: parameters, recovery, gates and the loop reference."""

from __future__ import annotations

import numpy as np
import pytest

from labelfactory.classes import NUSCENES_MEAN_SIZES
from labelfactory.geometry.iou import iou_3d
from labelfactory.lifting import GBSConfig, lift_frame
from labelfactory.lifting.frustum import camera_view
from labelfactory.lifting.gbs_fnp import FnPParams, box_templates, lift_camera, prepare, quantile_sorted
from tests.lifting.scene import box_on_ground, detections, rect_of, simulate_lidar, table_boxes


def test_published_parameters():
    cfg = GBSConfig(preset="fnp")
    assert cfg.score_threshold == 0.45
    assert cfg.size_priors == NUSCENES_MEAN_SIZES
    assert not cfg.keep_empty and not cfg.merge_cameras and cfg.nms_2d_iou == 0.4
    p = cfg.fnp
    assert (p.num_depths, p.num_yaws, p.size_scales, p.depth_quantiles, p.frustum_depth) == (6, 10, (0.957,), (0.0, 0.25), (2.0, 50.0))
    assert p.min_projected_iou == 0.3 and p.max_range == 50.0 and p.clamp_frustum


def test_sixty_candidates_yaw_modulo_pi_and_scaled_prior(camera):
    gt = box_on_ground(15.0, 2.0, 4.5, 1.85, 1.55, 0.4)
    view = camera_view(simulate_lidar(gt[None]), camera)
    prior = np.array(NUSCENES_MEAN_SIZES["car"])
    setup = prepare(view, rect_of(gt, camera), prior, FnPParams())
    assert setup.centres.shape == (6, 3) and setup.templates.shape == (10, 7)
    assert setup.centres.shape[0] * setup.templates.shape[0] == 60
    np.testing.assert_allclose(setup.templates[:, 6], np.linspace(0.0, np.pi, 10))
    np.testing.assert_allclose(setup.templates[:, 3:6], np.tile(0.957 * prior, (10, 1)))
    # the first centre is the (clamped) near face: at the nearest in-box return's depth or beyond
    assert np.linalg.norm(setup.centres[0]) <= np.linalg.norm(setup.centres[-1])


def test_recovers_a_car(camera):
    gt = box_on_ground(15.0, 2.0, 4.5, 1.85, 1.55, 0.4)
    pts = simulate_lidar(gt[None])
    props = lift_frame(pts, (camera,), detections("f", [("CAM", rect_of(gt, camera), "car", 0.9)]), GBSConfig(preset="fnp"))
    assert props.num_rows == 1
    box = table_boxes(props)[0]
    assert iou_3d(box[None], gt[None])[0, 0] > 0.5
    assert props.column("score").to_pylist() == [pytest.approx(0.9)]  # FnP keeps the 2D score
    assert props.column("method").to_pylist() == ["gbs:fnp"]
    assert -np.pi <= box[6] < np.pi


def test_score_threshold_drops_low_scores(camera):
    gt = box_on_ground(15.0, 2.0, 4.5, 1.85, 1.55, 0.4)
    pts = simulate_lidar(gt[None])
    rect = rect_of(gt, camera)
    dets = detections("f", [("CAM", rect, "car", 0.44), ("CAM", rect + 1.0, "car", 0.45)])
    props = lift_frame(pts, (camera,), dets, GBSConfig(preset="fnp", nms_2d_iou=1.0))
    assert props.column("det_id").to_pylist() == ["f:CAM:1"]


def test_class_wise_2d_nms(camera):
    gt = box_on_ground(15.0, 2.0, 4.5, 1.85, 1.55, 0.4)
    pts = simulate_lidar(gt[None])
    rect = rect_of(gt, camera)
    dets = detections("f", [("CAM", rect, "car", 0.9), ("CAM", rect + 2.0, "car", 0.8), ("CAM", rect, "truck", 0.7)])
    kept = lift_frame(pts, (camera,), dets, GBSConfig(preset="fnp")).column("det_id").to_pylist()
    assert kept == ["f:CAM:0", "f:CAM:2"]
    assert lift_frame(pts, (camera,), dets, GBSConfig(preset="fnp", nms_2d_iou=1.0)).num_rows == 3


def test_detection_without_points_is_dropped(camera):
    pts = simulate_lidar(np.zeros((0, 7)), fov_deg=(-25.0, -2.0))  # ground only
    sky = np.array([600.0, 10.0, 660.0, 60.0])  # above the horizon: no return projects there
    props = lift_frame(pts, (camera,), detections("f", [("CAM", sky, "car", 0.9)]), GBSConfig(preset="fnp"))
    assert props.num_rows == 0


def test_quantile_matches_numpy():
    v = np.sort(np.random.default_rng(0).uniform(0, 50, 37))
    for q in (0.0, 0.25, 0.5, 0.9, 1.0):
        assert quantile_sorted(v, q) == pytest.approx(np.quantile(v, q), rel=1e-12)


def test_templates_are_cached_per_prior():
    a = box_templates((4.0, 2.0, 1.5), FnPParams())
    assert box_templates((4.0, 2.0, 1.5), FnPParams()) is a


@pytest.mark.parametrize("seed", range(4))
def test_vectorised_equals_the_per_candidate_loop(camera, seed):
    rng = np.random.default_rng(seed)
    boxes = np.stack([box_on_ground(rng.uniform(6, 45), rng.uniform(-8, 8), *rng.uniform([0.5, 0.5, 1.0], [6, 2.5, 3]),
                                    rng.uniform(-np.pi, np.pi)) for _ in range(6)])
    pts = simulate_lidar(boxes, noise=0.03, seed=seed)
    view = camera_view(pts, camera)
    rects, priors = [], []
    for b in boxes:
        r = rect_of(b, camera) + rng.normal(0, 6, 4)
        rects.append(np.clip(np.sort(r.reshape(2, 2), axis=0).reshape(4), 0, [1280, 720, 1280, 720]))
        priors.append(b[3:6] * rng.uniform(0.8, 1.2, 3))
    rects, priors = np.array(rects), np.array(priors)
    fast = lift_camera(view, rects, priors, FnPParams())
    slow = lift_camera(view, rects, priors, FnPParams(), loop=True)
    assert sum(r is not None for r in fast) >= 3
    for a, b in zip(fast, slow):
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_array_equal(a.box, b.box)
            assert (a.score, a.iou, a.count, a.num_candidates) == (b.score, b.iou, b.count, b.num_candidates)
