"""Association on hand-made sequences: crossing objects, occlusion gaps, a static row of barriers,
a reversing vehicle, class gates."""

from __future__ import annotations

import numpy as np

from labelfactory.tracking.association import AssociationConfig, associate
from labelfactory.tracking.world import to_global
from tests.tracking.sequences import DT, ego_poses, scene, straight


def _tracks(frames, boxes, cfg=None):
    index = {f: k for k, f in enumerate(frames.frame_ids)}
    frame_of = np.array([index[f] for f in boxes.frame_ids])
    g = np.concatenate([to_global(boxes.boxes[i : i + 1], frames.poses[frame_of[i]]) for i in range(len(boxes))])
    return associate(frames.times, frame_of, g[:, :2], g[:, 3] * g[:, 4], boxes.classes, cfg or AssociationConfig())


def _assert_one_track_per_object(track_of, truth):
    """Every object's rows share one track and no track holds two objects."""
    by_object: dict[int, set] = {}
    by_track: dict[int, set] = {}
    for row, (obj, _) in truth.items():
        by_object.setdefault(obj, set()).add(int(track_of[row]))
        by_track.setdefault(int(track_of[row]), set()).add(obj)
    assert all(len(t) == 1 for t in by_object.values()), f"objects split over tracks: {by_object}"
    assert all(len(o) == 1 for o in by_track.values()), f"tracks mixing objects: {by_track}"


def test_crossing_objects_keep_their_tracks():
    n = 14
    objects = [dict(cls="car", size=(4.5, 1.9, 1.6), track=straight(20, -10, 0.0, 4.0, n)),
               dict(cls="car", size=(4.5, 1.9, 1.6), track=straight(13, -1.5, 3.0, 0.0, n)),  # opposing lanes 3.5 m apart
               dict(cls="car", size=(4.5, 1.9, 1.6), track=straight(27, -5.0, -3.0, 0.0, n))]
    frames, boxes, truth = scene(ego_poses(n, speed=4.0), objects, rng=np.random.default_rng(1), noise=0.2)
    track_of = _tracks(frames, boxes)
    _assert_one_track_per_object(track_of, truth)


def test_occlusion_gap_is_bridged_and_a_long_absence_is_a_new_track():
    n = 16
    short_gap = dict(cls="truck", size=(8, 2.5, 3), track=straight(10, 5, 6.0, 0, n), seen=lambda k: k not in (6, 7, 8))
    frames, boxes, truth = scene(ego_poses(n), [short_gap], noise=0.2)
    _assert_one_track_per_object(_tracks(frames, boxes), truth)
    long_gap = dict(short_gap, seen=lambda k: k < 4 or k > 12)  # 4.5 s unseen > max_gap_s
    frames, boxes, truth = scene(ego_poses(n), [long_gap], noise=0.2)
    assert len(set(_tracks(frames, boxes).tolist())) == 2


def test_tentative_track_dies_after_tentative_misses_confirmed_one_does_not():
    n = 8
    blip = dict(cls="bus", size=(11, 2.9, 3.5), track=[(30, 0, 0)] * n, seen=lambda k: k in (0, 3))
    frames, boxes, _ = scene(ego_poses(n, speed=0.0), [blip])
    one_miss = AssociationConfig(tentative_misses=1)
    assert len(set(_tracks(frames, boxes, one_miss).tolist())) == 2, "one hit then two misses: the tentative track died"
    assert len(set(_tracks(frames, boxes).tolist())) == 1, "the default (2) bridges two misses of a single sighting"
    far = dict(blip, seen=lambda k: k in (0, 4))
    frames, boxes, _ = scene(ego_poses(n, speed=0.0), [far])
    assert len(set(_tracks(frames, boxes).tolist())) == 2, "three misses: the tentative track died"
    steady = dict(blip, seen=lambda k: k in (0, 1, 4))
    frames, boxes, _ = scene(ego_poses(n, speed=0.0), [steady])
    assert len(set(_tracks(frames, boxes, one_miss).tolist())) == 1, "a confirmed track survives two misses (1 s < max_gap_s)"


def test_static_row_of_barriers_seen_from_a_moving_ego():
    n = 16
    row = [dict(cls="barrier", size=(0.5, 2.0, 1.0), track=[(15 + 2.2 * i, -4.0, 0.0)] * n) for i in range(8)]
    frames, boxes, truth = scene(ego_poses(n, speed=8.0), row, rng=np.random.default_rng(2), noise=0.25)
    _assert_one_track_per_object(_tracks(frames, boxes), truth)


def test_reversing_vehicle_stays_one_track():
    n = 16
    speed = np.r_[np.full(6, 3.0), np.linspace(3.0, -2.0, 4), np.full(6, -2.0)]
    x = 12 + np.r_[0, np.cumsum(speed[:-1] * DT)]
    car = dict(cls="car", size=(4.5, 1.9, 1.6), track=[(float(v), 3.0, 0.0) for v in x])
    frames, boxes, truth = scene(ego_poses(n, speed=0.0), [car], noise=0.15)
    _assert_one_track_per_object(_tracks(frames, boxes), truth)


def test_class_and_size_gates_keep_objects_apart_and_groups_join_classes():
    n = 6
    same_place = [dict(cls="truck", size=(8, 2.5, 3), track=[(20, 0, 0)] * n, seen=lambda k: k % 2 == 0),
                  dict(cls="bus", size=(8, 2.5, 3), track=[(20, 0, 0)] * n, seen=lambda k: k % 2 == 1)]
    frames, boxes, _ = scene(ego_poses(n, speed=0.0), same_place)
    assert len(set(_tracks(frames, boxes).tolist())) == 2, "different classes never share a track"
    joined = _tracks(frames, boxes, AssociationConfig(groups=[["truck", "bus"]]))
    assert len(set(joined.tolist())) == 1, "a class group may share a track"
    sizes = [dict(cls="truck", size=(8, 2.5, 3), track=[(20, 0, 0)] * n, seen=lambda k: k % 2 == 0),
             dict(cls="truck", size=(2, 1.0, 1), track=[(20, 0, 0)] * n, seen=lambda k: k % 2 == 1)]
    frames, boxes, _ = scene(ego_poses(n, speed=0.0), sizes)
    assert len(set(_tracks(frames, boxes).tolist())) == 2, "a footprint 10x smaller is another object"
