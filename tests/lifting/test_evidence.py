"""Evidence of a camera's detections: rect membership, shared returns, support / ground split,
thinning and depth clusters (one batch per camera)."""

from __future__ import annotations

import numpy as np

from labelfactory.lifting.evidence import depth_cluster_ids, gather_camera, rect_members, thin
from labelfactory.lifting.frustum import camera_view
from labelfactory.lifting.search_params import SearchParams
from labelfactory.lifting.ground import flat_ground
from tests.lifting.scene import GROUND_Z, box_on_ground, rect_of, simulate_lidar

CAR = box_on_ground(15.0, 2.0, 4.5, 1.85, 1.55, 0.4)
PED = box_on_ground(9.0, -2.0, 0.6, 0.6, 1.75, 0.0)


def test_rect_members_equal_the_dense_masks(camera):
    view = camera_view(simulate_lidar(np.stack([CAR, PED])), camera, min_depth=1.0)
    rects = np.array([rect_of(CAR, camera), rect_of(PED, camera), [0.0, 0.0, 1280.0, 720.0], [5.0, 5.0, 5.0, 9.0]])
    det, point = rect_members(view, rects)
    for k, rect in enumerate(rects):
        assert point[det == k].tolist() == np.flatnonzero(view.in_rect(rect)).tolist()
    assert np.all(np.diff(det) >= 0)


def test_thin_keeps_the_first_return_per_cell_and_spreads_the_limit():
    xyz = np.array([[0.01, 0, 0], [0.02, 0, 0], [0.5, 0, 0], [0.51, 0, 0], [0.01, 0, 0], [3.0, 0, 0]])
    group = np.array([0, 0, 0, 0, 1, 1])
    assert thin(xyz, group, voxel=0.1, limit=10).tolist() == [0, 2, 4, 5]
    many = np.column_stack([np.arange(100) * 0.2, np.zeros(100), np.zeros(100)])
    kept = thin(many, np.zeros(100, dtype=int), voxel=0.1, limit=8)
    assert kept.tolist() == np.linspace(0, 99, 8).astype(int).tolist()


def test_depth_clusters_split_on_gaps_and_groups():
    depth = np.array([10.0, 10.3, 14.0, 10.1, 5.0, 5.2])
    group = np.array([0, 0, 0, 0, 1, 1])
    cluster, order = depth_cluster_ids(depth, group, SearchParams())
    assert order.tolist() == [0, 3, 1, 2, 4, 5]
    assert cluster.tolist() == [0, 0, 0, 1, 2, 2]


def test_gather_camera_splits_and_weights_returns(camera):
    pts = simulate_lidar(np.stack([CAR, PED]), noise=0.01)
    view = camera_view(pts, camera, min_depth=1.0)
    ground = flat_ground(GROUND_Z)
    rect = rect_of(CAR, camera)
    rects = np.stack([rect, rect])  # two detections of one car: every return is shared by both
    priors = np.array([[4.5, 1.85, 1.55], [4.5, 1.85, 1.55]])
    p = SearchParams()
    a, b = gather_camera(view, rects, priors, ground.height_above(view.xyz), p)
    assert a.support.shape[0] == b.support.shape[0] > 10
    np.testing.assert_allclose(a.support_weight, 0.5)
    assert a.support.shape[0] <= p.max_points and a.ground_pts.shape[0] <= p.max_ground_points
    assert np.all(a.support[:, 2] - GROUND_Z >= p.ground_tolerance)
    assert np.all(a.ground_pts[:, 2] - GROUND_Z < p.ground_tolerance)
    np.testing.assert_array_equal(pts[a.support_rows, :3].astype(np.float64), a.support)
    sizes = [c.size for c in a.clusters]
    assert sizes == sorted(sizes, reverse=True) and sum(sizes) == a.support.shape[0]


def test_merged_evidence_keeps_a_shared_return_once(camera):
    pts = simulate_lidar(CAR[None], noise=0.01)
    view = camera_view(pts, camera, min_depth=1.0)
    rect = rect_of(CAR, camera)
    left, right = rect.copy(), rect.copy()
    left[2] = right[0] = (rect[0] + rect[2]) / 2.0 + 40.0  # overlapping halves
    ev_l, ev_r = gather_camera(view, np.stack([left, right]), np.array([[4.5, 1.85, 1.55]] * 2),
                               flat_ground(GROUND_Z).height_above(view.xyz), SearchParams())
    both = ev_l.merged(ev_r)
    assert len(set(both.support_rows.tolist())) == both.support.shape[0]
    assert set(both.support_rows.tolist()) == set(ev_l.support_rows.tolist()) | set(ev_r.support_rows.tolist())
    assert len(both.views) == 2
