"""nuscenes-submission: the results JSON goes back to the pool's LiDAR boxes; unknown velocity is NaN."""

from __future__ import annotations

import json
import math

import numpy as np

from labelfactory.eval.export import global_to_lidar, load_submission, read_nuscenes_submission
from labelfactory.export.nuscenes_submission import write

from .conftest import same_yaw


def test_round_trip(pool, tmp_path):
    (path,) = write(pool, tmp_path)
    payload = load_submission(path)
    assert payload["meta"]["use_lidar"] is True
    assert list(payload["results"]) == [f.frame_id for f in pool.frames]  # every sample, in run order
    for frame, b in pool:
        records = payload["results"][frame.frame_id]
        assert len(records) == len(b)
        assert [r["detection_name"] for r in records] == list(b.classes)
        np.testing.assert_allclose([r["detection_score"] for r in records], b.scores)
        boxes, vel = global_to_lidar([r["translation"] for r in records], [r["size"] for r in records],
                                     [r["rotation"] for r in records], [r["velocity"] for r in records],
                                     frame.lidar2ego, frame.ego2global)
        np.testing.assert_allclose(boxes[:, :6], b.boxes[:, :6], atol=1e-6)
        assert same_yaw(boxes[:, 6], b.boxes[:, 6])
        unknown = np.isnan(b.velocity).any(axis=1)
        assert unknown.any() and (~unknown).any()
        assert np.isnan(vel[unknown]).all()  # never [0, 0] for unknown
        np.testing.assert_allclose(vel[~unknown], b.velocity[~unknown], atol=1e-6)
    assert read_nuscenes_submission(path).velocity.shape == (pool.num_rows, 2)
    assert dict(pool.left_out) == {}


def test_unknown_velocity_is_nan_in_the_file(pool, tmp_path):
    (path,) = write(pool, tmp_path)
    payload = json.loads(path.read_text())  # Python's json, as the devkit reads it
    boxes = [r for records in payload["results"].values() for r in records]
    unknown = sum(int(np.isnan(b.velocity).any(axis=1).sum()) for _, b in pool)
    assert unknown > 0
    assert sum(math.isnan(r["velocity"][0]) and math.isnan(r["velocity"][1]) for r in boxes) == unknown


def test_more_boxes_than_the_devkit_allows_keeps_the_best_and_counts_the_rest(pool, tmp_path):
    from labelfactory.boxes import Boxes

    frame = pool.frames[0]
    b = pool.rows[frame.frame_id]
    many = Boxes.cat([b] * (600 // len(b) + 1))
    many = many.with_fields(scores=np.linspace(1.0, 0.0, len(many)))
    pool.rows[frame.frame_id] = many
    (path,) = write(pool, tmp_path)
    kept = load_submission(path)["results"][frame.frame_id]
    assert len(kept) == 500
    assert min(r["detection_score"] for r in kept) >= np.sort(many.scores)[-500]
    assert sum(pool.left_out.values()) == len(many) - 500
