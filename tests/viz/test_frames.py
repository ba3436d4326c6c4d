"""render_frame: Arrow label tables to a BEV + camera PNG set for one frame."""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow as pa
import pytest

from labelfactory.data.frame import Camera, Frame, GTBoxes
from labelfactory.errors import SchemaError
from labelfactory.viz.bev import BevView
from labelfactory.viz.colors import source_bgr
from labelfactory.viz.frames import render_frame, table_boxes

LABEL_BOXES = np.array([[10.5, 0, 0, 4, 2, 1.5, 0.1], [20, 5, 0, 7, 2.5, 3, 0], [-20, -20, 0, 4, 2, 1.5, 0]])


def _frame(tmp_path) -> Frame:
    pts = np.array([[5.0, 1.0, -1.0, 0.5], [12.0, -3.0, 0.0, 0.2]], dtype=np.float32)
    pts.tofile(tmp_path / "pts.bin")
    cv2.imwrite(str(tmp_path / "cam.png"), np.zeros((40, 60, 3), np.uint8))
    K = np.array([[30.0, 0, 30], [0, 30.0, 20], [0, 0, 1]])
    T = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
    gt = GTBoxes(np.array([[10.0, 0, 0, 4, 2, 1.5, 0]]), ["car"], [30], ["f0:0"])
    cam = Camera("CAM", str(tmp_path / "cam.png"), K, T, 60, 40)
    return Frame("f0", "s0", 0, str(tmp_path / "pts.bin"), "kitti_bin", (cam,), gt)


def _labels() -> pa.Table:
    return pa.table({
        "frame_id": ["f0", "f0", "other"],
        "class_name": ["car", "truck", "bus"],
        **{c: pa.array(LABEL_BOXES[:, i], pa.float32()) for i, c in enumerate("x y z l w h yaw".split())},
        "source": ["local", "gbs", "global"],
    })


def test_table_boxes_reads_source_or_method():
    boxes, classes, sources = table_boxes(_labels())
    assert boxes.shape == (3, 7) and list(classes) == ["car", "truck", "bus"]
    assert list(sources) == ["local", "gbs", "global"]
    props = _labels().drop_columns(["source"]).append_column("method", pa.array(["gbs:fnp"] * 3))
    assert list(table_boxes(props)[2]) == ["gbs:fnp"] * 3
    with pytest.raises(SchemaError, match="yaw"):
        table_boxes(_labels().drop_columns(["yaw"]), where="labels.parquet")


def test_render_frame_draws_only_the_frames_rows(tmp_path):
    paths = render_frame(_frame(tmp_path), _labels(), tmp_path / "viz", camera_scale=1.0, range_m=30.0)
    assert [p.name for p in paths] == ["f0_bev.png", "f0_CAM.png"]
    bev = cv2.imread(str(paths[0]))
    view = BevView(30.0, 8.0)
    mask = np.all(bev == np.array(source_bgr("gbs")), axis=-1)
    u, v = view.to_pixel_int(np.array([20.0, 5.0 + 1.25]))  # left side of the gbs truck
    assert mask[v, u]
    global_px = np.all(bev == np.array(source_bgr("global")), axis=-1)[view.top:]
    assert not global_px.any(), "a box of another frame was drawn"
    assert cv2.imread(str(paths[1])) is not None
