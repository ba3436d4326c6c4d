"""The default preset: recovery on hand-built scenes, empty detections, heading, scores."""

from __future__ import annotations

import numpy as np
import pytest

from labelfactory.classes import COMMON_SIZE_PRIORS
from labelfactory.geometry.iou import iou_3d
from labelfactory.lifting import GBSConfig, lift_frame
from tests.lifting.scene import box_on_ground, detections, rect_of, simulate_lidar, table_boxes

SCENE = {  # none occludes another from the sensor at the origin
    "car": box_on_ground(15.0, 2.0, 4.5, 1.85, 1.55, 0.4),
    "truck": box_on_ground(25.0, -6.0, 7.0, 2.5, 3.0, 1.2),
    "pedestrian": box_on_ground(8.0, 4.0, 0.6, 0.6, 1.75, 0.0),
    "barrier": box_on_ground(18.0, 13.0, 0.6, 2.0, 1.0, 1.0),
}


#: Annotated boxes enclose their object with a margin (mirrors, rounded bodies, limbs); the LiDAR
#: here sees surfaces 10 cm inside each labelled box, as the default preset's visibility model
#: expects (``search.surface_offset``).
ANNOTATION_MARGIN = 0.1


def surfaces(boxes: np.ndarray) -> np.ndarray:
    out = np.array(boxes, dtype=np.float64)
    out[:, 3:5] -= 2.0 * ANNOTATION_MARGIN
    return out


@pytest.fixture
def lifted(camera):
    pts = simulate_lidar(surfaces(np.stack(list(SCENE.values()))), noise=0.02)
    rows = [("CAM", rect_of(box, camera), cls, 0.8) for cls, box in SCENE.items()]
    return lift_frame(pts, (camera,), detections("f", rows), GBSConfig())


def test_recovers_every_box(lifted):
    assert lifted.num_rows == len(SCENE)
    boxes = table_boxes(lifted)
    for (cls, gt), box, name in zip(SCENE.items(), boxes, lifted.column("class_name").to_pylist()):
        assert name == cls
        assert np.hypot(*(box[:2] - gt[:2])) < 0.5, cls
        assert iou_3d(box[None], gt[None])[0, 0] > 0.5, cls
        assert abs((box[2] - box[5] / 2) - (gt[2] - gt[5] / 2)) < 0.15, cls  # rests on the ground


def test_scores_and_metadata(lifted):
    d = lifted.to_pydict()
    assert set(d["method"]) == {"gbs:default"}
    assert all(0.0 <= s <= sd for s, sd in zip(d["score"], d["score_2d"]))
    assert all(0.0 <= g <= 1.0 for g in d["score_geo"])
    assert all(n > 0 for n in d["num_points"])
    assert len(set(d["proposal_id"])) == lifted.num_rows


def test_heading_follows_the_ego_forward_axis(lifted):
    yaw = table_boxes(lifted)[:, 6]
    assert np.all(np.cos(yaw) >= 0)  # identity lidar2ego: forward is +x
    assert np.all((yaw >= -np.pi) & (yaw < np.pi))


def test_empty_detection_kept_with_lower_score(camera):
    far = box_on_ground(60.0, 3.0, 4.5, 1.85, 1.55, 0.0)  # beyond the LiDAR's range
    pts = simulate_lidar(np.zeros((0, 7)), max_range=40.0)
    dets = detections("f", [("CAM", rect_of(far, camera), "car", 0.8)])
    props = lift_frame(pts, (camera,), dets, GBSConfig())
    assert props.num_rows == 1
    box = table_boxes(props)[0]
    assert props.column("score")[0].as_py() <= 0.8 * GBSConfig().empty_score_scale + 1e-6
    assert np.hypot(*(box[:2] - far[:2])) < 8.0  # placed from the 2D box and the ground alone
    assert lift_frame(pts, (camera,), dets, GBSConfig(keep_empty=False)).num_rows == 0


def test_higher_2d_score_gives_higher_score(camera):
    gt = SCENE["car"]
    pts = simulate_lidar(surfaces(gt[None]))
    rect = rect_of(gt, camera)
    scores = [lift_frame(pts, (camera,), detections("f", [("CAM", rect, "car", s)]), GBSConfig()).column("score")[0].as_py()
              for s in (0.3, 0.9)]
    assert scores[0] < scores[1]


def test_priors_are_the_common_knowledge_table():
    assert GBSConfig().size_priors == COMMON_SIZE_PRIORS


def test_ground_returns_do_not_attract_the_box(camera):
    """A box-sized patch of ground in the 2D box: FnP's density term counts those returns, the
    default preset does not (the detection has no object support and stays empty)."""
    phantom = box_on_ground(12.0, 0.0, 4.5, 1.85, 1.55, 0.0)
    pts = simulate_lidar(np.zeros((0, 7)))
    dets = detections("f", [("CAM", rect_of(phantom, camera), "car", 0.8)])
    props = lift_frame(pts, (camera,), dets, GBSConfig())
    assert props.column("score")[0].as_py() <= 0.8 * GBSConfig().empty_score_scale + 1e-6
