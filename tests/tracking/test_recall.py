"""Recall and flicker: gap boxes need LiDAR returns and a free spot; flicker tracks are dropped;
every row keeps its provenance and says what the track changed."""

from __future__ import annotations

import numpy as np

from labelfactory.boxes import Boxes, object_array
from labelfactory.tracking.association import AssociationConfig
from labelfactory.tracking.recall import RecallConfig, lidar_support, track_score
from labelfactory.tracking.refinement import RefinementConfig
from labelfactory.tracking.scene import track_scene
from tests.tracking.sequences import ego_poses, no_gt, scene, straight

N = 10


def _run(frames, boxes, others=None, refine=RefinementConfig(), **recall):
    return track_scene(frames, boxes, others if others is not None else no_gt(), "s", AssociationConfig(),
                       refine, RecallConfig(**recall))


def _truck(**kw):
    return dict(cls="truck", size=(8, 2.5, 3), track=straight(10, 4, 6.0, 0, N), **kw)


def test_gap_frames_with_lidar_returns_get_an_interpolated_box_with_parents():
    frames, boxes, _ = scene(ego_poses(N), [_truck(seen=lambda k: k not in (4, 5))], noise=0.1)
    out, stats = _run(frames, boxes)
    added = out[np.array([s == "track" for s in out.sources])]
    assert stats.added == 2 and sorted(added.frame_ids) == ["f04", "f05"]
    assert all(c == ["added"] for c in added.changed)
    assert [list(p) for p in added.parents] == [["pool:3", "pool:4"]] * 2, "parents: the observations around the gap"
    assert set(added.track_ids) == {"s:0"} and np.isfinite(added.velocity).all()
    assert (added.scores < out.scores[out.sources != "track"].min()).all(), "an added box ranks below observed ones"
    assert list(out.frame_ids) == sorted(out.frame_ids), "rows come in frame order"


def test_no_box_where_the_gap_has_no_returns_or_the_spot_is_taken():
    frames, boxes, _ = scene(ego_poses(N), [_truck(seen=lambda k: k not in (4, 5), returns=lambda k: k != 5)], noise=0.1)
    out, stats = _run(frames, boxes)
    assert stats.added == 1 and list(out.frame_ids[out.sources == "track"]) == ["f04"]
    taken = Boxes(out.boxes[out.sources == "track"], frame_ids=object_array(["f04"]))
    _, stats = _run(frames, boxes, others=taken)
    assert stats.added == 0, "f04 is taken by another box and f05 has no returns"
    _, stats = _run(frames, boxes, fill_gaps=False)
    assert stats.added == 0


def test_flicker_is_dropped_and_a_confident_single_sighting_kept():
    ghost = dict(cls="bus", size=(11, 2.9, 3.5), track=[(30, -8, 0)] * N, seen=lambda k: k == 3, score=0.2)
    frames, boxes, _ = scene(ego_poses(N), [_truck(), ghost])
    out, stats = _run(frames, boxes)
    assert stats.flicker_dropped == 1 and "bus" not in set(out.classes)
    assert stats.dropped_ids == [str(boxes.ids[boxes.classes == "bus"][0])]
    sure = dict(ghost, score=0.9)
    frames, boxes, _ = scene(ego_poses(N), [_truck(), sure])
    out, stats = _run(frames, boxes)
    assert stats.flicker_dropped == 0
    bus = out[out.classes == "bus"]
    assert len(bus) == 1 and "score" in bus.changed[0] and np.isnan(bus.velocity).all()
    np.testing.assert_allclose(bus.scores, 0.9 / 3)


def test_track_score_and_changed_fields():
    assert track_score(np.array([0.6, 0.8]), RecallConfig()) == np.mean([0.6, 0.8]) * 2 / 3
    frames, boxes, _ = scene(ego_poses(N), [_truck()], noise=0.3, flip_heading=True)
    # the helper's returns fill the inner 80 % of each box: the footprint refit would (rightly) read
    # them as a smaller object, so it is off here, where the observed sizes are the true ones
    out, _ = _run(frames, boxes, refine=RefinementConfig(refit_footprint=False))
    assert all({"center", "yaw", "velocity"} <= set(c) for c in out.changed)
    assert all("size" not in c for c in out.changed), "observed sizes were right: unchanged"
    out, _ = _run(frames, boxes, rescore=False)
    np.testing.assert_allclose(out.scores, boxes.scores)


def test_lidar_support_leaves_ground_returns_out():
    box = np.array([[0.0, 0.0, 0.75, 4.0, 2.0, 1.5, 0.0]])
    ground = np.array([[0.5, 0.2, 0.05, 0.0], [1.0, -0.3, 0.1, 0.0]])
    body = np.array([[0.5, 0.2, 0.8, 0.0]])
    assert lidar_support(ground, box, 0.15)[0] == 0 and lidar_support(ground, box, 0.0)[0] == 2
    assert lidar_support(body, box, 0.15)[0] == 1
