"""detect2d stage declaration, config, prompts and the shared post-processing."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from labelfactory.classes import CLASSES
from labelfactory.data.frame import Frame
from labelfactory.detectors.base import Detections2D, finalize
from labelfactory.detectors.prompts import Caption, QuerySet, humanize
from labelfactory.errors import ConfigError, DataError
from labelfactory.schemas import DETECTIONS_2D
from labelfactory.stages.detect2d import STAGE, Detect2DConfig, detector_metadata, prompted_classes, run_frame, setup
from tests.detect2d.helpers import camera, detect, frame, run_config


def test_stage_declaration():
    assert (STAGE.name, STAGE.kind, STAGE.inputs) == ("detect2d", "map", ("ingest",))
    assert STAGE.schema is DETECTIONS_2D and STAGE.run_frame is run_frame and STAGE.setup is setup
    assert STAGE.config_type is Detect2DConfig and STAGE.shard_metadata is detector_metadata
    assert "classes" in STAGE.uses


def test_config_rejects_unknown_keys_at_every_level():
    assert Detect2DConfig().backend == "simulated"
    for bad in ({"backnd": "hf"}, {"hf": {"modelpath": "x"}}, {"file": {"fromat": "coco"}},
                {"simulated": {"jiter": 0.1}}, {"backend": "yolo"}, {"nms_iou": 1.5}):
        with pytest.raises(ValidationError):
            Detect2DConfig.model_validate(bad)


def test_every_split_class_is_prompted_seen_and_unseen():
    assert prompted_classes(run_config("novel4")) == CLASSES
    assert prompted_classes(run_config("custom", seen=["bus"], unseen=["car"])) == ("car", "bus")


def test_prompts():
    assert humanize("construction_vehicle") == "construction vehicle"
    q = QuerySet.build(("car", "traffic_cone"), ["a photo of a {name}", "{name}"], {"car": "automobile"})
    assert q.queries == ("a photo of a automobile", "automobile", "a photo of a traffic cone", "traffic cone")
    assert q.query_class == ("car", "car", "traffic_cone", "traffic_cone")
    cap = Caption.build(("car", "traffic_cone", "pedestrian"), "a {name}", {"pedestrian": "Person"})
    assert cap.text == "a car. a traffic cone. a person."
    assert [cap.text[a:b] for a, b in cap.spans] == ["car", "traffic cone", "person"]
    for bad in ("a photo", "{name} {name}", "a {name} {other}"):
        with pytest.raises(ConfigError, match="exactly once"):
            QuerySet.build(("car",), [bad])
    with pytest.raises(ConfigError, match="no prompt templates"):
        QuerySet.build(("car",), [])


def two_camera_frame() -> Frame:
    return frame(cameras=(camera("CAM_FRONT"), camera("CAM_LEFT", np.pi / 2)))


def test_finalize_clips_thresholds_orders_and_numbers():
    fr = two_camera_frame()
    dets = Detections2D(
        ["CAM_LEFT", "CAM_FRONT", "CAM_FRONT", "CAM_FRONT", "CAM_FRONT", "CAM_LEFT"],
        [[10, 10, 50, 50], [-20, 400, 100, 500], [900, 10, 950, 50], [5, 5, 25, 25], [6, 5, 26, 25], [0, 0, 5, 5]],
        [0.9, 0.8, 0.99, 0.05, 0.7, 0.3],
        ["car", "car", "car", "car", "car", "bus"],
    )
    out = finalize(dets, fr, min_score=0.1, nms_iou=0.5)
    # dropped: the box fully right of the 800 px image (zero area after clipping) and the 0.05 score
    assert list(out.cameras) == ["CAM_FRONT", "CAM_FRONT", "CAM_LEFT", "CAM_LEFT"]  # frame camera order
    np.testing.assert_allclose(out.boxes[0], [0, 400, 100, 450])  # clipped to the image
    np.testing.assert_allclose(out.scores, [0.8, 0.7, 0.9, 0.3])  # score order within camera
    table = out.to_table("f0", "test", "1")
    assert table.column("det_id").to_pylist() == ["f0:CAM_FRONT:0", "f0:CAM_FRONT:1", "f0:CAM_LEFT:0", "f0:CAM_LEFT:1"]


def test_finalize_nms_per_camera_and_class():
    fr = two_camera_frame()
    box = [100, 100, 200, 200]
    shifted = [105, 100, 205, 200]
    dets = Detections2D(["CAM_FRONT"] * 3 + ["CAM_LEFT"], [box, shifted, shifted, shifted],
                        [0.9, 0.8, 0.7, 0.6], ["car", "car", "truck", "car"])
    out = finalize(dets, fr, min_score=0.0, nms_iou=0.5)
    # the shifted car in CAM_FRONT goes; the truck (other class) and the CAM_LEFT car (other camera) stay
    assert sorted(zip(out.cameras, out.class_names, out.scores)) == [
        ("CAM_FRONT", "car", 0.9), ("CAM_FRONT", "truck", 0.7), ("CAM_LEFT", "car", 0.6)]
    assert len(finalize(dets, fr, min_score=0.0, nms_iou=None)) == 4


def test_finalize_rejects_bad_backend_output():
    fr = two_camera_frame()
    with pytest.raises(DataError, match="NaN"):
        finalize(Detections2D(["CAM_FRONT"], [[0, 0, np.nan, 1]], [0.5], ["car"]), fr, min_score=0, nms_iou=0.5)
    with pytest.raises(DataError, match="CAM_REAR"):
        finalize(Detections2D(["CAM_REAR"], [[0, 0, 1, 1]], [0.5], ["car"]), fr, min_score=0, nms_iou=0.5)


def test_frame_without_objects_gives_an_empty_table_in_schema():
    from labelfactory.detectors.simulated import SimulatedConfig

    table = detect(frame(), Detect2DConfig(simulated=SimulatedConfig(fp_per_image=0.0)))
    assert table.num_rows == 0 and table.schema.equals(DETECTIONS_2D, check_metadata=False)


def test_run_frame_without_setup_state_builds_the_backend():
    from labelfactory.runtime.stage import FrameContext

    fr = frame([[12.0, 0.0, 0.0, 4.5, 1.8, 1.5, 0.0]], ["car"])
    cfg = Detect2DConfig(min_score=0.0)
    config = run_config()
    a = run_frame(FrameContext(fr.frame_id, fr, cfg, config, {}, {}, None))
    assert a.equals(detect(fr, cfg, config))
