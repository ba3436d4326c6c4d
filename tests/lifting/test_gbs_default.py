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
    assert np.all(np.cos(yaw) >= -1e-6)  # identity lidar2ego: forward is +x (float32 yaws)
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


def test_batched_lshape_yaws_equal_one_group_at_a_time():
    from labelfactory.lifting.gbs_default import lshape_yaws

    rng = np.random.default_rng(7)
    groups = [rng.normal(size=(n, 2)) * [2.0, 0.5] for n in (3, 8, 20)]
    batched = lshape_yaws(np.concatenate(groups), np.array([g.shape[0] for g in groups]))
    for g, yaw in zip(groups, batched):
        assert yaw == lshape_yaws(g, np.array([g.shape[0]]))[0]
        assert 0.0 <= yaw < np.pi / 2


def _search_setup(camera):
    from labelfactory.lifting.evidence import gather_camera
    from labelfactory.lifting.frustum import camera_view
    from labelfactory.lifting.ground import flat_ground
    from labelfactory.lifting.objective import Objective
    from tests.lifting.scene import GROUND_Z

    boxes = np.stack(list(SCENE.values()))
    view = camera_view(simulate_lidar(surfaces(boxes), noise=0.02), camera, min_depth=1.0)
    rects = np.stack([rect_of(b, camera) for b in boxes])
    priors = np.array([COMMON_SIZE_PRIORS[c] for c in SCENE])
    p = GBSConfig().search
    ground = flat_ground(GROUND_Z)
    evs = gather_camera(view, rects, priors, ground.height_above(view.xyz), p)
    return Objective(evs, ground, p), p


def test_seed_selection_keeps_distinct_seeds_within_the_margin(camera):
    from labelfactory.lifting.gbs_default import lshape_seeds, select_seeds, sweep_seeds

    obj, p = _search_setup(camera)
    (o1, s1), (o2, s2) = sweep_seeds(obj, p), lshape_seeds(obj, p)
    owner, seeds = np.concatenate([o1, o2]), np.concatenate([s1, s2])
    values = obj.cheap(owner, seeds)
    chosen_owner, chosen = select_seeds(obj, owner, seeds, p)
    assert sorted(set(chosen_owner.tolist())) == list(range(len(SCENE)))  # every object keeps a seed
    for k in range(len(SCENE)):
        mine = chosen[chosen_owner == k]
        assert 1 <= len(mine) <= p.top_seeds
        d = np.hypot(*(mine[:, None, :2] - mine[None, :, :2]).transpose(2, 0, 1))
        min_dist = 0.5 * np.hypot(*obj.priors[k, :2])
        assert np.all(d[np.triu_indices(len(mine), 1)] >= min_dist)
        best = values[owner == k].max()
        assert np.all(obj.cheap(np.full(len(mine), k), mine) >= best - p.seed_margin - 1e-9)


def test_refinement_never_lowers_the_objective(camera):
    from labelfactory.lifting.gbs_default import pattern_search, sweep_seeds

    obj, p = _search_setup(camera)
    owner, seeds = sweep_seeds(obj, p)
    start = obj(owner, seeds)
    out_owner, boxes, values = pattern_search(obj, owner, seeds, p, prune_after=99)
    np.testing.assert_array_equal(out_owner, owner)
    np.testing.assert_allclose(values, obj(owner, boxes), atol=1e-6)
    assert np.all(values >= start - 1e-9) and np.any(values > start + 0.05)
