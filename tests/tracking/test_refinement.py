"""Per-track refinement: heading from motion (and a broken rule is caught), one size per rigid
track weighted by LiDAR support, one world box for static tracks, velocity in each LiDAR frame."""

from __future__ import annotations

import numpy as np
import pytest

from labelfactory.geometry.boxes import normalize_yaw
from labelfactory.tracking import refinement
from labelfactory.tracking.association import AssociationConfig
from labelfactory.tracking.kalman import MotionModel
from labelfactory.tracking.recall import RecallConfig
from labelfactory.tracking.refinement import RefinementConfig, fit_track, static_heading, weighted_median
from labelfactory.tracking.scene import track_scene
from labelfactory.tracking.world import to_lidar
from tests.tracking.sequences import DT, ego_poses, no_gt, scene, straight


def _run(frames, boxes, **recall):
    return track_scene(frames, boxes, no_gt(), "s", AssociationConfig(), RefinementConfig(), RecallConfig(**recall))


def _true_lidar_boxes(frames, objects, out):
    """The true LiDAR-frame box of each output row (the object whose track the row continues)."""
    rows = []
    for fid, box in zip(out.frame_ids, out.boxes):
        k = frames.frame_ids.index(fid)
        cands = []
        for o in objects:
            x, y, yaw = o["track"][k]
            l, w, h = o["size"]
            cands.append(to_lidar(np.array([[x, y, h / 2, l, w, h, yaw]]), frames.poses[k])[0])
        cands = np.array(cands)
        rows.append(cands[np.argmin(np.hypot(*(cands[:, :2] - box[:2]).T))])
    return np.array(rows)


def assert_headings_resolved(out, truth_boxes):
    """No refined heading is more than a quarter turn from the truth."""
    reversed_ = np.abs(normalize_yaw(out.boxes[:, 6] - truth_boxes[:, 6])) > np.pi / 2
    assert not reversed_.any(), f"{int(reversed_.sum())} of {len(out)} headings reversed"


def _moving_scene():
    n = 12
    objects = [dict(cls="truck", size=(8, 2.5, 3), track=straight(10, 4, 8, 0, n)),
               dict(cls="truck", size=(8, 2.5, 3), track=straight(40, -4, -6, 0.5, n))]
    frames, boxes, _ = scene(ego_poses(n, speed=5.0, yaw_rate=0.05), objects, noise=0.3, flip_heading=True)
    return frames, boxes, objects


def test_motion_resolves_reversed_headings_and_gives_velocity_in_the_lidar_frame():
    frames, boxes, objects = _moving_scene()
    out, stats = _run(frames, boxes)
    assert stats.moving == 2
    truth = _true_lidar_boxes(frames, objects, out)
    assert_headings_resolved(out, truth)
    # the true velocity, rotated into each LiDAR frame (the devkit's convention)
    for fid, vel, tid in zip(out.frame_ids, out.velocity, out.track_ids):
        k = frames.frame_ids.index(fid)
        v_true = np.array([8.0, 0.0]) if tid == "s:0" else np.array([-6.0, 0.5])
        R = frames.poses[k][:2, :2]
        assert np.linalg.norm(vel - R.T @ v_true) < 0.6, (fid, tid, vel, R.T @ v_true)


def test_a_broken_heading_rule_is_caught(monkeypatch):
    frames, boxes, objects = _moving_scene()
    honest = refinement.motion_heading
    monkeypatch.setattr(refinement, "motion_heading", lambda v, thr: honest(-v, thr))  # front and back swapped
    out, _ = _run(frames, boxes)
    with pytest.raises(AssertionError, match="headings reversed"):
        assert_headings_resolved(out, _true_lidar_boxes(frames, objects, out))


def test_reversing_vehicle_keeps_its_front():
    n = 16
    speed = np.r_[np.full(8, 4.0), np.linspace(4.0, -2.0, 3), np.full(5, -2.0)]
    x = 12 + np.r_[0, np.cumsum(speed[:-1] * DT)]
    car = [dict(cls="car", size=(4.5, 1.9, 1.6), track=[(float(v), 3.0, 0.0) for v in x])]
    frames, boxes, _ = scene(ego_poses(n, speed=0.0), car, noise=0.1, flip_heading=True)
    out, stats = _run(frames, boxes)
    assert stats.moving == 1
    np.testing.assert_allclose(normalize_yaw(out.boxes[:, 6]), 0.0, atol=0.25)


def test_one_size_per_track_weighted_by_lidar_support():
    times = np.arange(5) * DT
    boxes = np.array([[0, 0, 1, 4.0, 2.0, 1.5, 0.0]] * 5)
    boxes[:, 3] = [4.0, 4.1, 4.2, 6.0, 6.1]
    weights = np.array([10.0, 10.0, 10.0, 1.0, 1.0])  # the long boxes have little LiDAR support
    fit = fit_track(times, np.arange(5), boxes, weights, MotionModel(), RefinementConfig())
    assert not fit.moving
    np.testing.assert_allclose(fit.boxes[:, 3], 4.1)
    assert weighted_median(np.array([1.0, 2.0, 3.0]), np.array([1.0, 1.0, 5.0])) == 3.0


def test_static_track_is_one_world_box_with_the_majority_heading():
    n = 10
    barrier = [dict(cls="traffic_cone", size=(0.4, 0.4, 0.8), track=[(15.0, 3.0, 0.4)] * n)]
    frames, boxes, _ = scene(ego_poses(n, speed=6.0), barrier, rng=np.random.default_rng(3), noise=0.3, yaw_noise=0.1)
    out, stats = _run(frames, boxes)
    assert stats.moving == 0
    world = np.array([frames.poses[frames.frame_ids.index(f)] @ [b[0], b[1], b[2], 1.0] for f, b in zip(out.frame_ids, out.boxes)])
    np.testing.assert_allclose(world[:, :2] - world[0, :2], 0.0, atol=1e-6)
    assert np.hypot(world[0, 0] - 15.0, world[0, 1] - 3.0) < 0.3, "the fused centre averages the noise out"
    np.testing.assert_allclose(out.velocity, 0.0, atol=1e-9)
    yaws = np.array([0.1, 0.2, 0.15 + np.pi, 0.12])
    assert abs(static_heading(yaws, np.ones(4)) - 0.14) < 0.05


def test_height_rises_to_the_returns_over_the_footprint_and_the_bottom_stays():
    from labelfactory.boxes import Boxes

    n = 8
    cone = [dict(cls="traffic_cone", size=(0.4, 0.4, 1.2), track=[(15.0, 3.0, 0.0)] * n)]
    frames, boxes, _ = scene(ego_poses(n, speed=3.0), cone)
    low = boxes.boxes.copy()
    bottom = low[:, 2] - low[:, 5] / 2
    low[:, 5], low[:, 2] = 0.8, bottom + 0.4  # a prior 0.4 m too low
    out, _ = _run(frames, Boxes(low, **boxes.fields))
    assert (out.boxes[:, 5] > 1.0).all() and all("size" in c for c in out.changed)  # returns reach 0.9 * 1.2 m
    np.testing.assert_allclose(out.boxes[:, 2] - out.boxes[:, 5] / 2, bottom, atol=1e-6)
    flat, _ = track_scene(frames, Boxes(low, **boxes.fields), no_gt(), "s", AssociationConfig(),
                          RefinementConfig(refit_height=False), RecallConfig())
    np.testing.assert_allclose(flat.boxes[:, 5], 0.8)
