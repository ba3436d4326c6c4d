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


def test_kitti_run_gets_the_kitti_layout(kitti_run, tmp_path):
    from labelfactory.data.kitti import read_calib
    from labelfactory.eval.kitti_labels import parse_kitti_labels
    from labelfactory.export.kitti import write as write_kitti
    from labelfactory.export.pool import pool_of_tables

    from .conftest import KITTI

    cfg, frames_tbl, table = kitti_run
    (tmp_path / "pcdet").mkdir()
    (path,) = write(pool_of_tables(cfg, "fuse", cfg.run.dir, frames_tbl, table), tmp_path / "pcdet")
    labels_pool = pool_of_tables(cfg, "fuse", cfg.run.dir, frames_tbl, table)
    write_kitti(labels_pool, tmp_path)
    with open(path, "rb") as fh:
        infos = pickle.load(fh)
    assert [i["point_cloud"]["lidar_idx"] for i in infos] == [f.frame_id for f in labels_pool.frames]
    for info, (frame, b) in zip(infos, labels_pool):
        assert info["point_cloud"]["num_features"] == 4 and info["image"]["image_idx"] == frame.frame_id
        assert info["image"]["image_shape"].tolist() == [frame.cameras[0].height, frame.cameras[0].width]
        calib = info["calib"]
        original = read_calib(KITTI / "training" / "calib" / f"{frame.frame_id}.txt")
        # the same LiDAR -> image projection as P2 @ R0_rect @ Tr_velo_to_cam of the original file
        np.testing.assert_allclose((calib["P2"] @ calib["R0_rect"] @ calib["Tr_velo_to_cam"])[:3],
                                   original.K @ original.lidar2cam[:3], atol=1e-9)
        annos = info["annos"]
        written = parse_kitti_labels((tmp_path / "label_2" / f"{frame.frame_id}.txt").read_text())
        assert annos["name"].tolist() == written.kitti_type.tolist()
        np.testing.assert_allclose(annos["location"], written.location, atol=0.005)
        np.testing.assert_allclose(annos["dimensions"], written.hwl[:, [2, 0, 1]], atol=0.005)
        np.testing.assert_array_equal(annos["occluded"], written.occluded)
        np.testing.assert_array_equal(annos["gt_boxes_lidar"], b.boxes)  # every box of these frames is in view
        np.testing.assert_array_equal(annos["num_points_in_gt"], points_in(frame, b))
    # difficulty as OpenPCDet's get_kitti_obj_level, by hand for 000076 lines 1-3 (gt rows come first):
    # truncated 0.28 -> moderate, occluded 0 and 132 px -> easy, occluded 2 -> hard
    first = next(i for i in infos if i["point_cloud"]["lidar_idx"] == "000076")
    assert first["annos"]["difficulty"][:3].tolist() == [1, 0, 2]
