"""The velocity and size rules of a track (issue 14): velocity from the smoothed trajectory (not a
raw difference), weak boxes and boxes off the track's line pulling it less, short tracks of long
fast vehicles counted as moving, and the footprint from the returns pooled over the track, which
truncated observations cannot shrink."""

from __future__ import annotations

import numpy as np

from labelfactory.boxes import Boxes, object_array
from labelfactory.tracking.association import AssociationConfig
from labelfactory.tracking.kalman import MotionModel, smooth
from labelfactory.tracking.refinement import (RefinementConfig, centre_noise, fit_track, footprint_from_returns,
                                              off_track, robust_smooth)
from labelfactory.tracking.recall import RecallConfig
from labelfactory.tracking.scene import SceneFrames, track_scene
from tests.tracking.sequences import DT, ego_poses, no_gt

V = np.array([6.0, 2.0])  # m/s


def _cv_track(n: int, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (n,), true centres (n, 2) and noisy centres (n, 2) of a constant-velocity object."""
    times = np.arange(n) * DT
    truth = np.array([10.0, -3.0]) + times[:, None] * V
    return times, truth, truth + np.random.default_rng(seed).normal(0.0, noise, (n, 2))


def _boxes(centres: np.ndarray, length: float = 7.0) -> np.ndarray:
    yaw = np.arctan2(V[1], V[0])
    return np.array([[x, y, 1.5, length, 2.5, 3.0, yaw] for x, y in centres])


def test_smoothed_velocity_beats_the_raw_difference_on_a_noisy_constant_velocity_track():
    times, _, z = _cv_track(16, noise=0.4)
    xs, _ = smooth(MotionModel(), times, list(z))
    raw = np.diff(z, axis=0) / DT  # frame-to-frame differences of the observed centres
    err_smooth = np.hypot(*(xs[1:, 2:] - V).T).mean()
    err_raw = np.hypot(*(raw - V).T).mean()
    assert err_smooth < 0.5 * err_raw, (err_smooth, err_raw)
    assert err_smooth < 0.5


def test_a_noisier_measurement_moves_the_trajectory_less():
    times, truth, _ = _cv_track(6, noise=0.0)
    z = truth.copy()
    z[3] += [0.0, 2.0]  # one box 2 m off to the side
    plain, _ = smooth(MotionModel(), times, list(z))
    weak, _ = smooth(MotionModel(), times, list(z), noise=np.array([1, 1, 1, 4.0, 1, 1]))
    assert abs(weak[3, 1] - truth[3, 1]) < 0.5 * abs(plain[3, 1] - truth[3, 1])
    np.testing.assert_allclose(centre_noise(np.array([0.8, 0.2])), [1.0, 2.0])


def test_a_duplicate_box_off_the_line_is_left_out_of_the_velocity():
    times, truth, z = _cv_track(8, noise=0.1, seed=1)
    z[0] += [-1.0, 2.5]  # the first box is a duplicate beside the object (it starts the filter)
    boxes = _boxes(z)
    frames = np.arange(8)
    kept = fit_track(times, frames, boxes, np.ones(8), MotionModel(), RefinementConfig())
    naive = fit_track(times, frames, boxes, np.ones(8), MotionModel(), RefinementConfig(outlier_sigma=0.0))
    assert off_track(times, list(z), np.ones(8), 1.5, 1.5) == [0]
    err_kept = np.hypot(*(kept.velocity - V).T).mean()
    err_naive = np.hypot(*(naive.velocity - V).T).mean()
    assert kept.moving and err_kept < 0.3 and err_naive > 2 * err_kept, (err_kept, err_naive)
    assert np.hypot(*(kept.boxes[0, :2] - truth[0])) < 0.5, "the duplicate's row gets the trajectory's centre"


def test_a_bent_track_keeps_every_box_when_most_are_off_a_line():
    times = np.arange(5) * DT
    z = np.array([[0.0, 0.0], [1.5, 0.0], [0.0, 0.1], [1.4, 0.0], [0.1, 0.0]])  # a parked object's drifting boxes
    m, cfg = MotionModel(meas_std=0.1), RefinementConfig(outlier_sigma=3.0)
    assert len(off_track(times, list(z), np.ones(5), 0.3, 1.5)) > 5 / 3
    plain, _ = smooth(m, times, list(z))
    np.testing.assert_allclose(robust_smooth(m, times, list(z), np.ones(5), cfg), plain)
    z[2] = [0.75, 2.0]  # now one box of a line is off it: it alone is left out
    z[[0, 1, 3, 4], 0] = [0.0, 0.5, 1.5, 2.0]
    assert off_track(times, list(z), np.ones(5), 0.3, 1.5) == [2]
    assert abs(robust_smooth(m, times, list(z), np.ones(5), cfg)[2, 1]) < 0.2


def test_a_short_track_of_a_long_fast_vehicle_moves():
    """Two boxes 0.5 s apart of a 7.2 m truck at 7 m/s: it travels 3.5 m, less than its length."""
    times = np.arange(2) * DT
    boxes = np.array([[x, 0.0, 1.5, 7.2, 2.5, 3.0, 0.0] for x in (0.0, 3.5)])
    fit = fit_track(times, np.arange(2), boxes, np.ones(2), MotionModel(), RefinementConfig())
    assert fit.moving and np.allclose(fit.velocity, [7.0, 0.0], atol=0.5), fit.velocity
    parked = boxes.copy()
    parked[1, 0] = 1.2  # a drift of a sixth of its length: parked
    assert not fit_track(times, np.arange(2), parked, np.ones(2), MotionModel(), RefinementConfig()).moving


def test_two_boxes_whose_travel_crosses_their_axes_have_no_motion():
    """A truck box and a weak box 20 m away a second later, across its axis (the gate joined two
    objects): the track neither moves nor gets a velocity; the same travel along the axes moves."""
    times = np.array([0.0, 1.0])
    across = np.array([[0.0, 0.0, 1.5, 7.2, 2.5, 3.0, 0.0], [4.0, -19.6, 1.5, 7.2, 2.5, 3.0, 0.1]])
    cfg = RefinementConfig()
    assert fit_track(times, np.arange(2), across, np.ones(2), MotionModel(), cfg) is None
    along = across.copy()
    along[:, 6] = np.arctan2(-19.6, 4.0) + np.array([0.2, np.pi - 0.3])  # either way round, within 45 degrees
    fit = fit_track(times, np.arange(2), along, np.ones(2), MotionModel(), cfg)
    assert fit is not None and fit.moving
    square = across.copy()
    square[:, 3] = square[:, 4] = 0.5  # no axis (a cone's footprint): nothing to check
    assert fit_track(times, np.arange(2), square, np.ones(2), MotionModel(), cfg) is not None
    three = np.r_[across[:1], [[2.0, -9.8, 1.5, 7.2, 2.5, 3.0, 0.0]], across[1:]]
    assert fit_track(np.array([0.0, 0.5, 1.0]), np.arange(3), three, np.ones(3), MotionModel(), cfg) is not None

    pts = np.zeros((0, 4), dtype=np.float32)
    frames = SceneFrames(["f0", "f1"], times, ego_poses(2), lambda k: pts)
    pair = Boxes(across, ids=object_array(["a", "b"]), frame_ids=object_array(["f0", "f1"]),
                 classes=object_array(["truck", "truck"]), scores=np.array([0.4, 0.35]),
                 sources=object_array(["local", "local"]), parents=object_array([["p0"], ["p1"]]),
                 velocity=np.full((2, 2), np.nan))
    out, stats = track_scene(frames, pair, no_gt(), "s", AssociationConfig(max_speed=25.0), cfg, RecallConfig())
    assert len(set(out.track_ids)) == 1 and stats.moving == 0
    np.testing.assert_allclose(out.boxes[:, [0, 1, 6]], across[:, [0, 1, 6]])
    assert np.isnan(out.velocity).all(), "no velocity from an undetermined pair"


def _side(length: float, width: float, n: int, rng) -> np.ndarray:
    """Returns (n, 2) on the near side face and rear face of an object (box-local BEV)."""
    along = np.c_[rng.uniform(-length / 2, length / 2, n), np.full(n, -width / 2)]
    rear = np.c_[np.full(n, -length / 2), rng.uniform(-width / 2, width / 2, n)]
    return np.concatenate([along, rear])


def test_the_footprint_shrinks_to_the_returns_and_truncated_frames_do_not_pull_it_down():
    rng = np.random.default_rng(0)
    full = _side(6.8, 2.45, 40, rng)  # the truck is 6.8 x 2.45; its boxes carry the 7.2 x 2.6 prior
    truncated = full[full[:, 0] < -1.5]  # a frame where the front is out of view
    cfg = RefinementConfig()
    l, w = footprint_from_returns([full, truncated, truncated], 7.2, 2.6, cfg)
    np.testing.assert_allclose([l, w], [6.8, 2.45], atol=0.1)
    l_trunc, w_trunc = footprint_from_returns([truncated, truncated], 7.2, 2.6, cfg)
    assert l_trunc == 7.2, "only truncated views of the length: the length is kept"
    assert abs(w_trunc - 2.45) < 0.1, "the rear face spans the width"
    assert footprint_from_returns([full[:5]], 7.2, 2.6, cfg) == (7.2, 2.6), "too few returns: kept"
    big = _side(8.0, 3.0, 40, rng)
    assert footprint_from_returns([big], 7.2, 2.6, cfg) == (7.2, 2.6), "never grows"
    assert footprint_from_returns([full], 7.2, 2.6, RefinementConfig(refit_footprint=False)) == (7.2, 2.6)


def test_a_box_seen_once_takes_the_footprint_of_its_returns():
    rng = np.random.default_rng(3)
    xy = _side(6.8, 2.45, 400, rng) + [10.0, 4.0]  # the truck's returns (LiDAR frame), its box the prior
    pts = np.c_[xy, rng.uniform(0.3, 2.8, len(xy)), np.zeros(len(xy))].astype(np.float32)
    frames = SceneFrames(["f0", "f1"], np.array([0.0, DT]), ego_poses(2), lambda k: pts if k == 0 else pts[:0])
    box = Boxes(np.array([[10.0, 4.0, 1.5, 7.2, 2.6, 3.0, 0.0]]), ids=object_array(["pool:0"]),
                frame_ids=object_array(["f0"]), classes=object_array(["truck"]), scores=np.array([0.6]),
                sources=object_array(["local"]), parents=object_array([["p0"]]), velocity=np.full((1, 2), np.nan))

    def run(**refine):
        out, _ = track_scene(frames, box, no_gt(), "s", AssociationConfig(), RefinementConfig(**refine), RecallConfig())
        return out

    out = run()
    np.testing.assert_allclose(out.boxes[0, 3:5], [6.8, 2.45], atol=0.1)
    np.testing.assert_allclose(out.boxes[0, :2], [10.0, 4.0])
    assert "size" in out.changed[0]
    kept = run(refit_footprint=False, refit_height=False)
    np.testing.assert_allclose(kept.boxes[0], box.boxes[0])
    assert "size" not in kept.changed[0]
