"""The batched objective: padded point sets, chunking, cheap estimate, multi-view IoU, counting."""

from __future__ import annotations

import numpy as np

from labelfactory.geometry.boxes import count_points_in_boxes
from labelfactory.lifting.evidence import Evidence, View
from labelfactory.lifting.search_params import SearchParams
from labelfactory.lifting.ground import flat_ground
from labelfactory.lifting.lift import count_points_in_boxes_grid
from labelfactory.lifting.objective import PAIR_BUDGET, Objective, PointSets
from labelfactory.lifting.scoring import projected_rects
from tests.lifting.scene import GROUND_Z, box_on_ground, forward_camera, rect_of, simulate_lidar

CAR = box_on_ground(15.0, 2.0, 4.5, 1.85, 1.55, 0.4)


def _sets(sizes, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(n, 3)) for n in sizes], [rng.uniform(0.2, 1.0, n) for n in sizes]


def test_point_sets_are_padded_points_major():
    pts, w = _sets([3, 0, 5])
    ps = PointSets(pts, w)
    assert ps.x.shape == (5, 3) and ps.count.tolist() == [3, 0, 5]
    np.testing.assert_allclose(ps.y[:3, 0], pts[0][:, 1], rtol=1e-6)
    np.testing.assert_allclose(ps.weight[:, 1], 0.0)
    np.testing.assert_allclose(ps.length[:5, 2], np.linalg.norm(pts[2], axis=1), rtol=1e-6)


def test_subset_takes_linspace_rows_and_keeps_the_total_weight():
    pts, w = _sets([1, 2, 7, 16, 17, 40, 64])
    ps = PointSets(pts, w)
    for limit in (1, 2, 8):
        sub = ps.subset(np.full(len(pts), limit))
        for i, (p, wi) in enumerate(zip(pts, w)):
            rows = np.linspace(0, len(p) - 1, limit).astype(int) if len(p) > limit else np.arange(len(p))
            c = sub.count[i]
            assert c == rows.size
            np.testing.assert_allclose(sub.x[:c, i], p[rows, 0], rtol=1e-6)
            np.testing.assert_allclose(sub.weight[:c, i].sum(), wi.sum(), rtol=1e-5)


def test_chunks_cover_every_row_of_a_non_empty_set_once_within_budget():
    pts, w = _sets([0, 1, 5, 64, 64, 12, 3, 64, 30] * 40, seed=1)
    ps = PointSets(pts, w)
    owner = np.random.default_rng(2).integers(0, len(pts), 3000)
    seen = []
    for sel, width in ps.chunks(owner):
        assert width == ps.count[owner[sel]].max()
        assert sel.size * width <= max(PAIR_BUDGET, width)
        seen.append(sel)
    seen = np.sort(np.concatenate(seen))
    assert seen.tolist() == np.flatnonzero(ps.count[owner] > 0).tolist()


def _car_objective(params=SearchParams(), cameras=None):
    cameras = cameras or [forward_camera()]
    pts = simulate_lidar(CAR[None], noise=0.01).astype(np.float64)[:, :3]
    inside = count_points_in_boxes(pts, CAR[None], margin=0.3) > 0
    near = np.abs(pts[:, 0] - CAR[0]) < 4.0
    support = pts[near & (pts[:, 2] > GROUND_Z + 0.2)][:64]
    ground_pts = pts[near & (pts[:, 2] <= GROUND_Z + 0.2)][:32]
    assert inside.any() and support.shape[0] > 10
    views = [View(cam, rect_of(CAR, cam)) for cam in cameras]
    ev = Evidence(views, np.array([4.5, 1.85, 1.55]), support, np.ones(support.shape[0]), ground_pts)
    return Objective([ev], flat_ground(GROUND_Z), params)


def test_cheap_estimate_is_the_exact_objective_when_nothing_is_left_out():
    p = SearchParams(lite_points=64, lite_ground_points=32)
    obj = _car_objective(p)
    rng = np.random.default_rng(3)
    boxes = np.repeat(CAR[None], 30, axis=0) + rng.normal(0, [0.5, 0.5, 0, 0.3, 0.2, 0.1, 0.3], (30, 7))
    owner = np.zeros(30, dtype=int)
    np.testing.assert_allclose(obj.cheap(owner, boxes), obj(owner, boxes), atol=1e-5)  # in-image boxes
    assert obj(owner[:1], CAR[None].copy())[0] > np.median(obj(owner, boxes))  # the true box scores well


def test_iou_averages_over_the_views():
    left, right = forward_camera("A", yaw=0.0), forward_camera("B", yaw=0.3)
    obj = _car_objective(cameras=[left, right])
    boxes = CAR[None] + np.array([[0.4, -0.3, 0, 0, 0, 0, 0.1]])
    expected = []
    for cam in (left, right):
        r, _ = projected_rects(boxes, cam)
        t = rect_of(CAR, cam)
        inter = max(0.0, min(r[0, 2], t[2]) - max(r[0, 0], t[0])) * max(0.0, min(r[0, 3], t[3]) - max(r[0, 1], t[1]))
        union = (r[0, 2] - r[0, 0]) * (r[0, 3] - r[0, 1]) + (t[2] - t[0]) * (t[3] - t[1]) - inter
        expected.append(inter / union)
    np.testing.assert_allclose(obj.iou(np.zeros(1, dtype=int), boxes), np.mean(expected), atol=1e-9)


def test_grid_counting_equals_the_reference():
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(-40, 40, 5000), rng.uniform(-40, 40, 5000), rng.uniform(-2, 2, 5000)])
    boxes = np.column_stack([rng.uniform(-45, 45, 60), rng.uniform(-45, 45, 60), rng.uniform(-1, 1, 60),
                             rng.uniform(0.3, 12, 60), rng.uniform(0.3, 3, 60), rng.uniform(0.5, 3, 60),
                             rng.uniform(-4, 4, 60)])
    boxes[0, :3] = pts[0]  # a point exactly at a box centre and one on a face
    boxes[1, :2] = pts[1, :2] - [boxes[1, 3] / 2.0 * np.cos(boxes[1, 6]), boxes[1, 3] / 2.0 * np.sin(boxes[1, 6])]
    boxes[1, 2] = pts[1, 2]
    np.testing.assert_array_equal(count_points_in_boxes_grid(pts, boxes), count_points_in_boxes(pts, boxes))
    assert count_points_in_boxes_grid(pts, np.zeros((0, 7))).shape == (0,)
