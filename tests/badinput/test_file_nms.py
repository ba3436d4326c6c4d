"""Imported detections (the ``file`` backend) are not thinned by a 2D NMS unless one is configured;
the other backends keep the 0.5 default (and with it their cache keys)."""

from __future__ import annotations

import json

from labelfactory.config import load_config
from labelfactory.detectors.file import FileConfig
from labelfactory.stages.detect2d import Detect2DConfig
from tests.detect2d.helpers import camera, detect, frame


def _overlapping_coco(tmp_path) -> tuple[str, str]:
    coco = {"images": [{"id": 1, "file_name": "a.jpg"}], "categories": [{"id": 1, "name": "car"}],
            "annotations": [{"image_id": 1, "category_id": 1, "bbox": [100, 100, 80, 60], "score": 0.9},
                            {"image_id": 1, "category_id": 1, "bbox": [104, 102, 80, 60], "score": 0.8}]}
    (tmp_path / "d.json").write_text(json.dumps(coco))
    (tmp_path / "m.json").write_text(json.dumps({"a.jpg": {"frame_id": "f0", "camera": "CAM_FRONT"}}))
    return str(tmp_path / "d.json"), str(tmp_path / "m.json")


def test_file_detections_keep_their_overlaps_by_default(tmp_path):
    path, image_map = _overlapping_coco(tmp_path)
    file = FileConfig(path=path, format="coco", image_map=image_map)
    fr = frame(cameras=(camera("CAM_FRONT"),))
    default = Detect2DConfig(backend="file", file=file)
    assert default.nms_iou == 1.0
    assert detect(fr, default).num_rows == 2
    assert detect(fr, Detect2DConfig(backend="file", nms_iou=0.5, file=file)).num_rows == 1


def test_other_backends_keep_the_default_nms_and_cache_key():
    cfg = load_config(None)
    assert cfg.detect2d.nms_iou == 0.5 and cfg.model_dump(mode="json")["detect2d"]["nms_iou"] == 0.5
    assert load_config(None, ['detect2d.backend="file"', "detect2d.nms_iou=0.3"]).detect2d.nms_iou == 0.3
