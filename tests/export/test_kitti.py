"""kitti: label_2 files in the camera frame with a score column; on the real KITTI frames the seen
GT of the pool comes back as the original label lines, byte for byte in the numeric fields."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from labelfactory.data.kitti import read_calib
from labelfactory.errors import DataError
from labelfactory.eval.kitti_labels import parse_kitti_labels, read_kitti_labels
from labelfactory.export.kitti import write
from labelfactory.export.pool import pool_of_tables

from .conftest import KITTI, same_yaw


def test_seen_gt_round_trips_to_the_original_label_lines(kitti_run, tmp_path):
    cfg, frames_tbl, table = kitti_run
    pool = pool_of_tables(cfg, "fuse", cfg.run.dir, frames_tbl, table)
    paths = write(pool, tmp_path)
    compared = 0
    for frame, b in pool:
        original = (KITTI / "training" / "label_2" / f"{frame.frame_id}.txt").read_text().splitlines()
        written = (tmp_path / "label_2" / f"{frame.frame_id}.txt").read_text().splitlines()
        assert (tmp_path / "calib" / f"{frame.frame_id}.txt").read_bytes() == \
            (KITTI / "training" / "calib" / f"{frame.frame_id}.txt").read_bytes()
        gt_lines = [w for w, s in zip(written, b.sources) if s == "gt"]  # gt rows come first, all in the image
        gt_ids = [p[0] for p, s in zip(b.parents, b.sources) if s == "gt"]
        assert len(gt_lines) == len(gt_ids) > 0
        for line, gt_id in zip(gt_lines, gt_ids):
            source = original[int(gt_id.rpartition(":")[2])].split()
            fields = line.split()
            assert fields[1:15] == source[1:15], (gt_id, line)
            assert fields[15] == "1.0000"
            compared += 1
    assert compared == int((table.column("source").to_numpy(zero_copy_only=False) == "gt").sum())
    assert len(paths) == 2 * len(pool.frames)


def test_pseudo_labels_come_back_as_lidar_boxes(kitti_run, tmp_path):
    cfg, frames_tbl, table = kitti_run
    pool = pool_of_tables(cfg, "fuse", cfg.run.dir, frames_tbl, table)
    write(pool, tmp_path)
    for frame, b in pool:
        lidar2rect = np.linalg.inv(read_calib(tmp_path / "calib" / f"{frame.frame_id}.txt").rect2lidar)
        back = read_kitti_labels(tmp_path / "label_2" / f"{frame.frame_id}.txt", lidar2rect)
        assert len(back) == len(b)  # every box of these frames is in the image
        np.testing.assert_allclose(back.boxes[:, :6], b.boxes[:, :6], atol=0.01)  # 2 decimals
        assert same_yaw(back.boxes[:, 6], b.boxes[:, 6], atol=0.02)
        np.testing.assert_allclose(back.scores, b.scores, atol=5e-5)
        assert list(back.classes) == list(b.classes)


def test_boxes_outside_the_image_are_counted_not_dropped_silently(kitti_run, tmp_path):
    from labelfactory.boxes import Boxes

    cfg, frames_tbl, table = kitti_run
    pool = pool_of_tables(cfg, "fuse", cfg.run.dir, frames_tbl, table)
    frame = pool.frames[0]
    b = pool.rows[frame.frame_id]
    behind = b[np.arange(len(b)) == len(b) - 1]
    behind = Boxes(behind.boxes * np.array([-1, 1, 1, 1, 1, 1, 1]), **{**behind.fields, "sources": behind.sources})
    pool.rows[frame.frame_id] = Boxes.cat([b, behind])
    write(pool, tmp_path)
    assert dict(pool.left_out) == {"outside the camera image": 1}
    assert len((tmp_path / "label_2" / f"{frame.frame_id}.txt").read_text().splitlines()) == len(b)
    info = json.loads(pool.write_manifest(tmp_path, "kitti").read_text())
    assert info["rows_left_out"] == {"outside the camera image": 1} and info["rows_written"] == info["rows"] - 1


def test_other_datasets_use_the_first_camera_and_write_its_calibration(pool, tmp_path):
    write(pool, tmp_path)
    for frame, b in pool:
        camera = frame.cameras[0]
        calib = read_calib(tmp_path / "calib" / f"{frame.frame_id}.txt")
        np.testing.assert_allclose(calib.K, camera.K, atol=1e-9)
        np.testing.assert_allclose(np.linalg.inv(calib.rect2lidar), camera.lidar2cam, atol=1e-9)
        labels = parse_kitti_labels((tmp_path / "label_2" / f"{frame.frame_id}.txt").read_text())
        assert np.all(labels.truncated == 0) and np.all(labels.occluded == 0)
        assert not any(math.isnan(s) for s in labels.score)
    written = sum(len(parse_kitti_labels((tmp_path / "label_2" / f"{f.frame_id}.txt").read_text())) for f in pool.frames)
    assert written + sum(pool.left_out.values()) == pool.num_rows


def test_unlabelled_kitti_data_exports_without_label_files(kitti_run, tmp_path):
    import shutil

    from labelfactory.data.adapters import DatasetConfig

    cfg, frames_tbl, table = kitti_run
    root = tmp_path / "unlabelled" / "training"
    for sub in ("velodyne", "image_2", "calib"):
        shutil.copytree(KITTI / "training" / sub, root / sub)
    cfg = cfg.model_copy(update={"dataset": DatasetConfig(kind="kitti", root=str(root.parent))})
    pseudo = table.filter(np.array(table.column("source").to_pylist()) != "gt")
    pool = pool_of_tables(cfg, "predict", cfg.run.dir, frames_tbl, pseudo)
    (tmp_path / "out").mkdir()
    write(pool, tmp_path / "out")
    written = sum(len(parse_kitti_labels((tmp_path / "out" / "label_2" / f"{f.frame_id}.txt").read_text()))
                  for f in pool.frames)
    assert written == pool.num_rows > 0
    gt = pool_of_tables(cfg, "fuse", cfg.run.dir, frames_tbl, table)
    with pytest.raises(DataError, match="label file not found"):
        write(gt, tmp_path / "out")
