"""Return cover: extremes against brute force, the two moves on hand-built boxes, frame invariance,
the calibration's choice, and the teacher applying it to unseen classes only."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from labelfactory.classes import CLASS_INDEX
from labelfactory.geometry.boxes import points_to_box_local
from labelfactory.models import TeacherConfig, build_model, collate, make_local_queries
from labelfactory.models.cover import (CHAIN_GAP, GROUND_CLEARANCE, MAX_ABOVE, MIN_INSIDE, ReturnExtremes, chain_end,
                                       cover_returns, return_extremes)
from labelfactory.models.transfer import COVER_REACHES, OutOfFold, TransferCalibration, calibrate
from tests.models.test_teacher import sample

BOX = np.array([10.0, -4.0, 0.8, 4.0, 2.0, 1.6, 0.7])  # bottom at z = 0


def _extremes(points: np.ndarray, boxes: np.ndarray, reaches=COVER_REACHES, frames=None) -> ReturnExtremes:
    pts = torch.from_numpy(np.asarray(points, dtype=np.float64))
    frames = np.zeros(len(boxes), np.int64) if frames is None else np.asarray(frames)
    return return_extremes(pts, torch.zeros(len(pts), dtype=torch.int64), torch.from_numpy(np.asarray(boxes, float)),
                           torch.from_numpy(frames), reaches)


def _world(box: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Box-frame points (n, 3) -> lidar frame."""
    c, s = np.cos(box[6]), np.sin(box[6])
    return np.c_[box[0] + local[:, 0] * c - local[:, 1] * s, box[1] + local[:, 0] * s + local[:, 1] * c, box[2] + local[:, 2]]


def _side(box, x_from, x_to, y, n=20, z=0.0):
    """Returns on a line along x at box-frame lateral offset ``y``, height ``z`` above the centre."""
    return _world(box, np.c_[np.linspace(x_from, x_to, n), np.full(n, y), np.full(n, z)])


def _patch(box, x0, x1, y0, y1, z=0.0, step=0.1):
    """Returns on a horizontal grid over ``[x0, x1] x [y0, y1]`` of the box frame, ``step`` apart."""
    gx, gy = np.meshgrid(np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step), indexing="ij")
    return _world(box, np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, z)])


def _chain_brute(values, start, gap):
    end = start
    for v in sorted(x for x in values if x > start):
        if v - end > gap:
            break
        end = v
    return end


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-2, 2), max_size=12), st.floats(-1, 1), st.floats(0.05, 0.5))
def test_chain_end_matches_a_walk(values, start, gap):
    v = torch.tensor([values + [-np.inf]], dtype=torch.float64)
    got = chain_end(v, torch.tensor([start], dtype=torch.float64), gap)
    assert got.item() == pytest.approx(_chain_brute(values, start, gap))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_extremes_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    boxes = np.c_[rng.uniform(-5, 5, (3, 2)), rng.uniform(0.3, 1.5, 1 * 3).reshape(3, 1), rng.uniform(0.4, 5, (3, 3)),
                  rng.uniform(-np.pi, np.pi, 3)]
    pts = np.c_[rng.uniform(-8, 8, (400, 2)), rng.uniform(-0.5, 3.5, 400)]
    ext = _extremes(pts, boxes)
    for i, b in enumerate(boxes):
        loc = points_to_box_local(pts, b[None])[0]
        half = b[3:6] / 2
        body = (loc[:, 2] > -half[2] + GROUND_CLEARANCE) & (loc[:, 2] <= half[2] + MAX_ABOVE)
        foot = body & (np.abs(loc[:, :2]) <= half[:2]).all(axis=1)
        assert ext.inside[i] == foot.sum()
        assert ext.top[i] == (loc[foot, 2].max() if foot.any() else -np.inf)
        for j, r in enumerate(COVER_REACHES):
            for a in (0, 1):
                w = body & (np.abs(loc[:, a]) <= half[a] + r) & (np.abs(loc[:, 1 - a]) <= half[1 - a])
                if not foot.any():
                    assert ext.hi[i, j, a] == -np.inf and ext.lo[i, j, a] == np.inf
                    continue
                hi = _chain_brute(loc[w, a], loc[foot, a].max(), CHAIN_GAP)
                lo = -_chain_brute(-loc[w, a], -loc[foot, a].min(), CHAIN_GAP)
                assert ext.hi[i, j, a] == pytest.approx(hi) and ext.lo[i, j, a] == pytest.approx(lo)


def test_returns_beyond_a_face_shift_the_box_by_protrusion_plus_margin_up_to_the_cap_per_axis():
    # The object's top reaches 0.12 m beyond the box's left face (y = +1.0); its right side is inside.
    pts = _patch(BOX, -1.8, 1.8, -0.88, 1.12, z=0.5, step=0.1)
    ext = _extremes(pts, BOX[None])
    moved = cover_returns(BOX[None], ext, margin=0.05, cap=0.25, top_margin=None)[0]
    local = points_to_box_local(moved[None, :3], BOX[None])[0, 0]
    np.testing.assert_allclose(local, [0.0, 0.17, 0.0], atol=1e-9)  # 0.12 + 0.05 to the left, nothing along x
    np.testing.assert_allclose(moved[3:], BOX[3:])  # size and yaw never change
    capped = cover_returns(BOX[None], ext, margin=0.15, cap=0.1, top_margin=None)[0]
    assert np.hypot(*(capped[:2] - BOX[:2])) == pytest.approx(0.1)
    assert (cover_returns(BOX[None], ext, 0.05, 0.0, None) == BOX).all()  # cap 0: no shift


def test_a_neighbour_beyond_the_gap_is_not_covered():
    body = _patch(BOX, -1.8, 1.8, -0.9, 0.9, z=0.5)
    far = _side(BOX, -1.8, 1.8, 0.9 + CHAIN_GAP + 0.05)  # the next object, a gap away
    near = _side(BOX, -1.8, 1.8, 0.9 + CHAIN_GAP - 0.05)  # the same surface, one scan step on
    beside = _patch(BOX, 2.05, 2.2, 1.05, 1.2)  # beyond the front face but beside the box: not the front
    ext = _extremes(np.r_[body, far, beside], BOX[None])
    np.testing.assert_allclose(cover_returns(BOX[None], ext, 0.0, 0.5, None)[0], BOX, atol=1e-12)
    moved = cover_returns(BOX[None], _extremes(np.r_[body, near], BOX[None]), 0.0, 0.5, None)[0]
    local = points_to_box_local(moved[None, :3], BOX[None])[0, 0]
    np.testing.assert_allclose(local, [0.0, 0.9 + CHAIN_GAP - 0.05 - 1.0, 0.0], atol=1e-9)


def test_returns_beyond_both_faces_cancel_and_sparse_boxes_stay():
    both = _patch(BOX, -1.8, 1.8, -1.1, 1.1, z=0.5)  # wider than the box on both sides
    np.testing.assert_allclose(cover_returns(BOX[None], _extremes(both, BOX[None]), 0.05, 0.25, None)[0], BOX, atol=1e-12)
    sparse = np.r_[_side(BOX, 1.95, 2.0, 0.0, n=MIN_INSIDE - 1), _side(BOX, 2.1, 2.2, 0.0, n=5)]
    np.testing.assert_allclose(cover_returns(BOX[None], _extremes(sparse, BOX[None]), 0.05, 0.25, 0.0)[0], BOX)


def test_ground_and_canopy_returns_never_move_a_box():
    body = _patch(BOX, -1.8, 1.8, -0.9, 0.9, z=0.5)
    ground = _side(BOX, -1.8, 1.8, 1.05, z=-0.8 + GROUND_CLEARANCE / 2)  # the road, one scan step past the face
    canopy = np.r_[_side(BOX, -1.8, 1.8, 1.05, z=0.8 + MAX_ABOVE + 0.1), _patch(BOX, -1.0, 1.0, -0.5, 0.5, z=0.8 + MAX_ABOVE + 0.1)]
    ext = _extremes(np.r_[ground, canopy, body], BOX[None])
    np.testing.assert_allclose(cover_returns(BOX[None], ext, 0.0, 0.5, 0.0)[0], BOX, atol=1e-12)
    lifted = _side(BOX, -1.8, 1.8, 1.05, z=0.0)  # the same line as a body return: it is covered
    assert not np.allclose(cover_returns(BOX[None], _extremes(np.r_[body, lifted], BOX[None]), 0.0, 0.5, 0.0)[0], BOX)


def test_the_cover_does_not_depend_on_which_side_is_called_length():
    """Barriers and cones reach the cover described long side first (l, w exchanged, a quarter turn)."""
    from labelfactory.models.box_coder import long_side_first

    pts = np.r_[_patch(BOX, -1.7, 2.1, -0.95, 1.1, z=0.3), _side(BOX, -1.0, 1.0, 0.0, z=0.95)]
    swapped = long_side_first(BOX[None], np.array([True]))
    a = cover_returns(BOX[None], _extremes(pts, BOX[None]), 0.05, 0.25, 0.0)
    b = long_side_first(cover_returns(swapped, _extremes(pts, swapped), 0.05, 0.25, 0.0), np.array([True]), inverse=True)
    assert not np.allclose(a, BOX[None])
    np.testing.assert_allclose(b, a, atol=1e-9)


def test_a_frame_without_points_leaves_its_boxes_alone():
    pts = _patch(BOX, -1.7, 2.1, -0.95, 1.1, z=0.3)
    boxes = np.stack([BOX, BOX])
    ext = _extremes(pts, boxes, frames=[0, 1])  # every point is frame 0's
    assert ext.inside[1] == 0 and ext.inside[0] >= MIN_INSIDE
    moved = cover_returns(boxes, ext, 0.05, 0.25, 0.0)
    assert not np.allclose(moved[0], BOX)
    np.testing.assert_allclose(moved[1], BOX)


def test_the_top_rises_to_the_highest_return_and_never_drops():
    low = _side(BOX, -1.5, 1.5, 0.0, z=0.3)  # 0.5 m below the top
    np.testing.assert_allclose(cover_returns(BOX[None], _extremes(low, BOX[None]), 0.0, 0.0, 0.05)[0], BOX)
    high = np.r_[low, _side(BOX, -1.0, 1.0, 0.2, z=0.95)]  # 0.15 m above the top
    raised = cover_returns(BOX[None], _extremes(high, BOX[None]), 0.0, 0.0, 0.05)[0]
    assert raised[5] == pytest.approx(1.6 + 0.2)
    assert raised[2] - raised[5] / 2 == pytest.approx(0.0)  # the bottom stays on the ground
    np.testing.assert_allclose(np.r_[raised[:2], raised[3:5], raised[6]], np.r_[BOX[:2], BOX[3:5], BOX[6]])


@settings(max_examples=25, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-30, 30), st.floats(-30, 30))
def test_the_cover_moves_with_the_scene(turn, dx, dy):
    """Rotating and translating the whole scene about +z moves the covered box the same way."""
    pts = np.r_[_patch(BOX, -1.8, 2.15, -0.8, 1.08, z=0.3), _side(BOX, -1.5, 1.5, 0.0, z=0.9)]
    c, s = np.cos(turn), np.sin(turn)
    rot = lambda p: np.c_[p[:, 0] * c - p[:, 1] * s + dx, p[:, 0] * s + p[:, 1] * c + dy, p[:, 2]]  # noqa: E731
    moved_box = np.r_[rot(BOX[None, :3])[0], BOX[3:6], BOX[6] + turn]
    a = cover_returns(BOX[None], _extremes(pts, BOX[None]), 0.05, 0.25, 0.0)[0]
    assert np.hypot(*(a[:2] - BOX[:2])) > 0.1 and a[5] > BOX[5]  # it did move
    b = cover_returns(moved_box[None], _extremes(rot(pts), moved_box[None]), 0.05, 0.25, 0.0)[0]
    np.testing.assert_allclose(b[:3], rot(a[None, :3])[0], atol=1e-9)
    np.testing.assert_allclose(b[3:6], a[3:6], atol=1e-9)


def _covered_oof(classes, n, offset, clutter=False, seed=0):
    """Seen-class pairs whose GBS box sits ``offset`` m to the right of the GT (GT's returns on its
    left and right sides; with ``clutter``, returns of something else 0.1 m left of the GT), probes
    predicting nothing."""
    rng = np.random.default_rng(seed)
    labels, boxes, targets, points, frames = [], [], [], [], []
    for k, c in enumerate(classes):
        for i in range(n):
            gt = np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), 0.8, 4.0, 2.0, 1.6, rng.uniform(-3, 3)])
            b = gt.copy()
            b[:2] -= offset * np.array([-np.sin(gt[6]), np.cos(gt[6])])  # to the right in its own frame
            labels.append(CLASS_INDEX[c])
            boxes.append(b)
            targets.append(gt)
            points.append(np.r_[_patch(gt, -1.9, 1.9, -0.96, 0.96, z=0.4, step=0.16),
                                _side(gt, -1.0, 1.0, 1.1) if clutter else np.zeros((0, 3))])
            frames.append(len(frames))
    pts = np.concatenate(points)
    point_frame = np.repeat(np.arange(len(points)), [len(p) for p in points])
    boxes = np.asarray(boxes)
    ext = return_extremes(torch.from_numpy(pts), torch.from_numpy(point_frame), torch.from_numpy(boxes),
                          torch.from_numpy(np.asarray(frames)), COVER_REACHES)
    m = len(labels)
    identity = np.tile([0.0, 0, 0, 0, 0, 0, 0, 1], (m, 1))
    return OutOfFold(np.asarray(labels), boxes, np.asarray(targets), identity, np.zeros(m), ext)


def test_calibration_takes_the_cover_when_it_helps_every_held_out_class():
    cal = calibrate(_covered_oof(["car", "pedestrian", "barrier"], 12, 0.2), 2.0)
    assert cal.cover_cap >= 0.2 and cal.cover_margin == pytest.approx(0.04, abs=0.05)
    pc = cal.per_class["car"]["center"]
    assert pc["cover"] < 0.05 < pc["gbs"]


def test_calibration_leaves_the_cover_off_when_it_hurts_a_held_out_class():
    helps = _covered_oof(["car", "pedestrian"], 12, 0.2)
    hurts = _covered_oof(["barrier"], 12, -0.05, clutter=True, seed=1)  # clutter would pull it further off
    both = OutOfFold.concat([helps, hurts])
    assert calibrate(both, 2.0).cover_cap == 0.0
    assert calibrate(both, 2.0, max_harm=10.0).cover_cap > 0  # the plain class-balanced optimum would take it


def test_the_teacher_covers_unseen_boxes_before_their_correction():
    from labelfactory.models.box_coder import apply_correction, long_side_first
    from labelfactory.models.teacher_decode import refine
    from labelfactory.models.transfer import ensemble, scale_correction

    cfg = TeacherConfig.tiny(unseen_classes=("truck", "barrier"))
    model = build_model(cfg, 0)

    def queries(gt, names):
        b = gt[:3] + [0.3, 0.3, 0, 0, 0, 0, 0.0]
        b[1, 3:5] = [0.5, 2.5]  # a barrier described width first, as nuScenes does: swapped in the stream
        return make_local_queries(b, ["truck", "barrier", "car"])

    held = collate([sample(100, cfg, queries)])
    model.set_transfer(TransferCalibration(0.5, 0.5, 0.0, 1.0))
    plain = refine(model, held)[0].boxes
    cal = TransferCalibration(0.5, 0.5, 0.0, 1.0, cover_margin=0.05, cover_cap=0.5, top_margin=0.0)
    model.set_transfer(cal)
    assert model.transfer_calibration == cal
    covered = refine(model, held)[0].boxes
    model.eval()
    with torch.no_grad():
        out = model(held).local
    assert out.swapped.tolist() == [False, True, False] and out.has_cells.all()
    k, _ = ensemble(out.probe_correction.double().numpy(), torch.sigmoid(out.probe_flip_logit).double().numpy())
    k = scale_correction(k[:2], 0.5, 0.5, 0.0)
    q = held.local[0]
    seen_as = long_side_first(q.boxes[:2], out.swapped[:2])
    ext = return_extremes(held.points, held.point_batch, torch.from_numpy(seen_as), torch.zeros(2, dtype=torch.int64), (cal.reach,))
    assert ext.inside[0] >= MIN_INSIDE
    no_flip = np.zeros(2, bool)
    expected = long_side_first(apply_correction(cal.cover(seen_as, ext), k, no_flip, cfg.max_log_scale), out.swapped[:2], inverse=True)
    np.testing.assert_allclose(covered[:2], expected, atol=1e-6)  # unseen: cover, then the correction
    after = cal.cover(apply_correction(seen_as, k, no_flip, cfg.max_log_scale), ext)
    assert not np.allclose(covered[0], after[0], atol=1e-6)  # (not the other way round)
    assert not np.allclose(covered[0], plain[0])
    np.testing.assert_allclose(covered[2], plain[2])  # seen car: the teacher's own correction, no cover
    assert cal.to_json()["top_margin"] == 0.0 and TransferCalibration().to_json()["top_margin"] is None
