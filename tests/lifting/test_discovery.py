"""Class-agnostic discovery: clustering scales, box fit, objectness, NMS, empty inputs."""

from __future__ import annotations

import numpy as np
import pytest

from labelfactory.geometry.iou import iou_3d
from labelfactory.lifting import DiscoveryConfig, discover_frame
from labelfactory.lifting.discovery import cluster_labels, fit_cluster_box
from labelfactory.lifting.ground import flat_ground
from labelfactory.schemas import PROPOSALS
from labelfactory.stages import discovery as discovery_stage
from tests.lifting.scene import GROUND_Z, box_on_ground, detections, rect_of, simulate_lidar, table_boxes


@pytest.mark.parametrize("method", ["components", "dbscan"])
def test_cluster_scales(method):
    rng = np.random.default_rng(0)
    a = rng.normal([0, 0, 0], 0.05, (30, 3))
    b = rng.normal([0.8, 0, 0], 0.05, (30, 3))
    lonely = np.array([[5.0, 5.0, 0.0]])
    pts = np.concatenate([a, b, lonely])
    fine = cluster_labels(pts, 0.3, 3, method)
    coarse = cluster_labels(pts, 1.0, 3, method)
    assert len(set(fine[:60])) == 2 and fine[-1] == -1  # two blobs; the lone point is noise
    assert len(set(coarse[:60])) == 1


def test_cluster_box_fit_is_yaw_aligned_and_on_the_ground():
    box = box_on_ground(10.0, 2.0, 4.0, 1.8, 1.5, 0.5)
    rng = np.random.default_rng(1)
    local = rng.uniform(-0.5, 0.5, (400, 3)) * box[3:6]
    c, s = np.cos(box[6]), np.sin(box[6])
    pts = np.column_stack([local[:, 0] * c - local[:, 1] * s + box[0], local[:, 0] * s + local[:, 1] * c + box[1],
                           local[:, 2] + box[2]])
    pts = pts[pts[:, 2] > GROUND_Z + 0.3]  # the bottom is lost with the ground returns
    fit = fit_cluster_box(pts, flat_ground(GROUND_Z))
    assert iou_3d(fit[None], box[None])[0, 0] > 0.85
    assert fit[3] >= fit[4]


def test_discovers_objects_without_priors(camera):
    # a bin-sized object labelled "car": discovery must not impose the car prior
    odd = box_on_ground(12.0, 1.0, 1.2, 0.8, 1.1, 0.2)
    car = box_on_ground(20.0, -5.0, 4.5, 1.85, 1.55, 0.4)
    pts = simulate_lidar(np.stack([odd, car]), noise=0.02)
    dets = detections("f", [("CAM", rect_of(odd, camera), "car", 0.9), ("CAM", rect_of(car, camera), "car", 0.8)])
    props = discover_frame(pts, (camera,), dets, DiscoveryConfig())
    assert props.schema.equals(PROPOSALS) and set(props.column("method").to_pylist()) == {"discovery"}
    boxes = table_boxes(props)
    for gt in (odd, car):
        assert np.min(np.hypot(boxes[:, 0] - gt[0], boxes[:, 1] - gt[1])) < 1.0
    best_odd = boxes[np.argmin(np.hypot(boxes[:, 0] - odd[0], boxes[:, 1] - odd[1]))]
    assert best_odd[3] < 2.0  # sized by its returns, not by a class prior
    # merged across scales and detections: no two kept boxes overlap above the NMS threshold
    ious = iou_3d(boxes, boxes)
    assert np.all(ious[np.triu_indices(len(boxes), 1)] <= DiscoveryConfig().nms_iou + 1e-9)
    d = props.to_pydict()
    assert all(0 <= s <= s2 for s, s2 in zip(d["score"], d["score_2d"]))
    assert len(set(d["proposal_id"])) == props.num_rows


def test_empty_inputs(camera):
    pts = simulate_lidar(np.zeros((0, 7)))
    assert discover_frame(pts, (camera,), detections("f", []), DiscoveryConfig()).num_rows == 0
    ground_only = detections("f", [("CAM", np.array([500.0, 400.0, 700.0, 500.0]), "car", 0.9)])
    props = discover_frame(pts, (camera,), ground_only, DiscoveryConfig())
    assert props.num_rows == 0 and props.schema.equals(PROPOSALS)


def test_stage_declaration():
    st = discovery_stage.STAGE
    assert st.name == "discovery" and st.inputs == ("ingest", "detect2d") and st.config_type is DiscoveryConfig
    assert st.schema.equals(PROPOSALS)
