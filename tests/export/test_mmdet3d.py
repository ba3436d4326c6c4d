"""mmdet3d: the info .pkl reads back through the repo's nuscenes-info adapter."""

from __future__ import annotations

import pickle

import numpy as np

from labelfactory.data.nuscenes_info import NuScenesInfoAdapter
from labelfactory.export.mmdet3d import write
from labelfactory.export.pool import points_in

from .conftest import same_yaw

PLAIN = (dict, list, str, int, float, bool, type(None))


def _plain(value) -> bool:
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    if isinstance(value, list):
        return all(_plain(v) for v in value)
    return type(value) in PLAIN


def test_round_trip_through_the_info_adapter(pool, tmp_path):
    (path,) = write(pool, tmp_path)
    with open(path, "rb") as fh:
        info = pickle.load(fh)
    assert _plain(info)  # plain Python values only: no numpy, no classes of this package
    assert set(info) == {"metainfo", "data_list"}

    adapter = NuScenesInfoAdapter(tmp_path)
    assert adapter.list_frames() == [f.frame_id for f in pool.frames]
    for frame, b in pool:
        back = adapter.load(frame.frame_id)
        assert back.scene_id == frame.scene_id and back.timestamp == frame.timestamp
        assert back.lidar_path == frame.lidar_path
        np.testing.assert_allclose(back.lidar2ego, frame.lidar2ego)
        np.testing.assert_allclose(back.ego2global, frame.ego2global)
        assert [c.name for c in back.cameras] == [c.name for c in frame.cameras]
        for c, d in zip(back.cameras, frame.cameras):
            np.testing.assert_allclose(c.K, d.K)
            np.testing.assert_allclose(c.lidar2cam, d.lidar2cam)
            assert (c.width, c.height, c.image_path) == (d.width, d.height, d.image_path)
        assert list(back.gt.classes) == list(b.classes)
        np.testing.assert_allclose(back.gt.boxes[:, :6], b.boxes[:, :6])
        assert same_yaw(back.gt.boxes[:, 6], b.boxes[:, 6], atol=1e-12)
        np.testing.assert_array_equal(back.gt.velocity, b.velocity)  # NaN stays NaN
        np.testing.assert_array_equal(back.gt.num_points, points_in(frame, b))
