"""openpcdet: the info list holds the pool in OpenPCDet's keys and box convention."""

from __future__ import annotations

import pickle

import numpy as np

from labelfactory.export.openpcdet import write
from labelfactory.export.pool import points_in


def test_round_trip(pool, tmp_path):
    (path,) = write(pool, tmp_path)
    assert path.name.endswith(".pkl") and "_infos_" in path.name
    with open(path, "rb") as fh:
        infos = pickle.load(fh)
    assert isinstance(infos, list) and [i["token"] for i in infos] == [f.frame_id for f in pool.frames]
    for info, (frame, b) in zip(infos, pool):
        for value in info.values():
            assert isinstance(value, (str, float, list, np.ndarray)), type(value)
        assert info["lidar_path"] == frame.lidar_path and info["sweeps"] == []
        np.testing.assert_allclose(info["ref_from_car"] @ frame.lidar2ego, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(info["car_from_global"] @ frame.ego2global, np.eye(4), atol=1e-9)
        boxes = info["gt_boxes"]
        assert boxes.shape == (len(b), 9) and boxes.dtype == np.float64
        np.testing.assert_array_equal(boxes[:, :7], b.boxes)  # x, y, z, dx, dy, dz, heading: the same convention
        np.testing.assert_array_equal(boxes[:, 7:], b.velocity)
        np.testing.assert_array_equal(info["gt_boxes_velocity"][:, :2], b.velocity)
        assert info["gt_names"].tolist() == list(b.classes)
        assert info["gt_boxes_token"].tolist() == list(b.ids)
        np.testing.assert_array_equal(info["num_lidar_pts"], points_in(frame, b))
        np.testing.assert_array_equal(info["gt_scores"], b.scores)
    assert sum(int(i["num_lidar_pts"].sum()) for i in infos) > 0
