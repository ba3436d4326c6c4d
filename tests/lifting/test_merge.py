"""Cross-camera merging: grouping rules and one box for an object seen by two cameras."""

from __future__ import annotations

import numpy as np

from labelfactory.geometry.iou import iou_3d
from labelfactory.lifting import GBSConfig, lift_frame
from labelfactory.lifting.merge import merge_groups
from tests.lifting.scene import box_on_ground, detections, forward_camera, rect_of, simulate_lidar, table_boxes


def _groups(boxes, classes, cameras):
    return [g.tolist() for g in merge_groups(np.asarray(boxes, dtype=float), np.array(classes), np.array(cameras), 0.1, 1.0)]


def test_grouping_rules():
    car = [10.0, 0.0, -1.0, 4.5, 1.8, 1.5, 0.0]
    near = [10.4, 0.2, -1.0, 4.5, 1.8, 1.5, 0.1]
    far = [20.0, 0.0, -1.0, 4.5, 1.8, 1.5, 0.0]
    assert _groups([car, near], ["car", "car"], ["A", "B"]) == [[0, 1]]
    assert _groups([car, near], ["car", "car"], ["A", "A"]) == [[0], [1]]  # same camera: two objects
    assert _groups([car, near], ["car", "truck"], ["A", "B"]) == [[0], [1]]
    assert _groups([car, far], ["car", "car"], ["A", "B"]) == [[0], [1]]
    ped = [5.0, 5.0, -1.0, 0.6, 0.6, 1.7, 0.0]
    ped_shifted = [5.7, 5.0, -1.0, 0.6, 0.6, 1.7, 0.0]  # no BEV overlap, centres 0.7 m apart
    assert _groups([ped, ped_shifted], ["pedestrian"] * 2, ["A", "B"]) == [[0, 1]]
    assert merge_groups(np.zeros((0, 7)), np.array([]), np.array([]), 0.1, 1.0) == []


def test_a_row_of_objects_on_a_seam_is_not_chained_into_one():
    """Barriers 0.9 m apart seen by both cameras: every cross-camera pair is within the merge
    distance, but each camera's detections are distinct objects - pairs, not one chain."""
    row = [[7.0, 11.0 + 0.9 * k, -1.3, 0.6, 2.0, 1.0, 0.0] for k in range(4)]
    seen_by_b = [[b[0] + 0.05, b[1] + 0.1, *b[2:]] for b in row]
    groups = _groups(row + seen_by_b, ["barrier"] * 8, ["A"] * 4 + ["B"] * 4)
    assert groups == [[0, 4], [1, 5], [2, 6], [3, 7]]


def test_object_on_a_camera_seam_gives_one_box():
    left, right = forward_camera("A", yaw=0.0), forward_camera("B", yaw=1.2)  # overlap 27-42 deg
    gt = box_on_ground(12.0, 8.1, 4.5, 1.85, 1.55, 0.6)  # at 34 deg: in both images
    pts = simulate_lidar(gt[None], azimuth_range_deg=(-45.0, 115.0))
    dets = detections("f", [("A", rect_of(gt, left), "car", 0.8), ("B", rect_of(gt, right), "car", 0.7)])
    merged = lift_frame(pts, (left, right), dets, GBSConfig())
    assert merged.num_rows == 1
    assert merged.column("det_id").to_pylist() == ["f:A:0"]  # the higher-scoring detection leads
    assert iou_3d(table_boxes(merged), gt[None])[0, 0] > 0.5
    assert lift_frame(pts, (left, right), dets, GBSConfig(merge_cameras=False)).num_rows == 2
    assert lift_frame(pts, (left, right), dets, GBSConfig(preset="fnp")).num_rows == 2  # FnP: no fusion
