"""Dataset backend: the adapter's own 2D annotations as score-1.0 detections."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from labelfactory.data.adapters import DatasetConfig
from labelfactory.detectors.dataset import DatasetDetector
from labelfactory.errors import DataError, UnknownClassError
from labelfactory.geometry.projection import box_to_image_rect
from labelfactory.stages.detect2d import Detect2DConfig, detector_metadata
from tests.detect2d.helpers import assert_valid_detections, boxes_of, camera, detect, frame, rect_iou, run_config

REAL = Path(__file__).resolve().parents[1] / "fixtures" / "real"


class FakeAdapter:
    name = "fake"

    def __init__(self, annotations):
        self.annotations = annotations

    def annotations_2d(self, frame_id):
        return self.annotations[frame_id]


def ann(camera, x1, y1, x2, y2, cls):
    return {"camera": camera, "x1": x1, "y1": y1, "x2": x2, "y2": y2, "class_name": cls}


def test_annotations_become_score_one_detections_without_nms():
    anns = {"f0": [ann("CAM_FRONT", 10, 10, 50, 90, "pedestrian"), ann("CAM_FRONT", 12, 10, 52, 90, "pedestrian"),
                   ann("CAM_FRONT", 700, 300, 900, 500, "car"), ann("CAM_FRONT", 100, 100, 200, 150, "bus")]}
    fr = frame()
    detector = DatasetDetector(FakeAdapter(anns), ("car", "pedestrian", "bus"))
    table = detect(fr, Detect2DConfig(backend="dataset", nms_iou=0.3), state=detector)
    assert_valid_detections(table, fr)
    assert table.num_rows == 4  # the two overlapping pedestrians are distinct objects: no NMS
    assert set(table.column("score").to_pylist()) == {1.0}
    assert table.column("detector").to_pylist()[0] == "dataset:fake"
    assert boxes_of(table).max(axis=0)[2] == 800  # the car is clipped to the 800 px wide image


def test_annotations_of_unprompted_classes_are_skipped():
    anns = {"f0": [ann("CAM_FRONT", 10, 10, 50, 90, "pedestrian"), ann("CAM_FRONT", 100, 100, 200, 150, "bus")]}
    table = detect(frame(), Detect2DConfig(backend="dataset"),
                   state=DatasetDetector(FakeAdapter(anns), ("bus",)))
    assert table.column("class_name").to_pylist() == ["bus"]


@pytest.mark.parametrize(
    "bad, error, match",
    [
        ({"camera": "CAM_FRONT", "x1": 1, "y1": 1, "x2": 5, "class_name": "car"}, DataError, "lacks keys"),
        (ann("CAM_FRONT", 10, 10, 5, 20, "car"), DataError, "non-finite or empty"),
        (ann("CAM_FRONT", 1, 1, 5, 5, "spaceship"), UnknownClassError, "spaceship"),
        (ann("CAM_NOPE", 1, 1, 5, 5, "car"), DataError, "CAM_NOPE"),
    ],
)
def test_bad_annotations_raise_naming_the_frame(bad, error, match):
    with pytest.raises(error, match=match) as err:
        detect(frame(), Detect2DConfig(backend="dataset"), state=DatasetDetector(FakeAdapter({"f0": [bad]}), ("car",)))
    assert "f0" in str(err.value)


def test_metadata_says_gt_derived():
    meta = detector_metadata(Detect2DConfig(backend="dataset"))
    assert meta["gt_derived"] == "true" and meta["simulated"] == "false"


@pytest.mark.skipif(not (REAL / "nuscenes_demo").is_dir(),
                    reason="tests/fixtures/real/nuscenes_demo (real nuScenes frame) not present")
def test_real_nuscenes_info_cam_instances_match_projected_gt():
    from labelfactory.data.adapters import make_adapter

    dataset = DatasetConfig(kind="nuscenes-info", root=str(REAL / "nuscenes_demo"))
    adapter = make_adapter(dataset)
    (frame_id,) = adapter.list_frames()
    fr = adapter.load(frame_id)
    config = run_config(dataset=dataset)
    table = detect(fr, Detect2DConfig(backend="dataset"), config)  # setup builds the adapter itself
    assert_valid_detections(table, fr)
    assert table.num_rows == len(adapter.annotations_2d(frame_id)) > 50
    assert table.column("detector").to_pylist()[0] == "dataset:nuscenes-info"
    # every annotated box sits on a projected GT box of the same class (mmdet3d projects the same GT)
    for cam in fr.cameras:
        sub = table.filter(np.array(table.column("camera").to_pylist()) == cam.name)
        if not sub.num_rows:
            continue
        rects, valid = box_to_image_rect(fr.gt.boxes, cam.K, cam.lidar2cam, cam.width, cam.height)
        iou = rect_iou(boxes_of(sub), rects[valid])
        best = iou.argmax(axis=1)
        assert np.median(iou.max(axis=1)) > 0.8
        same = np.array(sub.column("class_name").to_pylist()) == fr.gt.classes[valid][best]
        assert same.mean() > 0.9


@pytest.mark.skipif(not (REAL / "kitti").is_dir(), reason="tests/fixtures/real/kitti (real KITTI frames) not present")
def test_real_kitti_label_2_boxes():
    from labelfactory.data.adapters import make_adapter

    dataset = DatasetConfig(kind="kitti", root=str(REAL / "kitti"))
    adapter = make_adapter(dataset)
    frame_id = adapter.list_frames()[0]
    fr = adapter.load(frame_id)
    table = detect(fr, Detect2DConfig(backend="dataset"), run_config(dataset=dataset))
    assert_valid_detections(table, fr)
    assert table.num_rows == len(adapter.annotations_2d(frame_id)) > 0
