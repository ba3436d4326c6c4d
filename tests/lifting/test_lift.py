"""lift_frame contract: schema, empty and degenerate inputs, bad input errors, config, stage."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from labelfactory.config import load_config
from labelfactory.data.frame import Frame
from labelfactory.errors import ConfigError, DataError, SchemaError
from labelfactory.geometry.boxes import count_points_in_boxes
from labelfactory.lifting import GBSConfig, lift_frame
from labelfactory.runtime.stage import FrameContext
from labelfactory.schemas import PROPOSALS
from labelfactory.stages import gbs as gbs_stage
from tests.lifting.scene import box_on_ground, detections, rect_of, simulate_lidar, table_boxes

CAR = box_on_ground(15.0, 2.0, 4.5, 1.85, 1.55, 0.4)


@pytest.fixture
def points():
    return simulate_lidar(CAR[None])


@pytest.mark.parametrize("preset", ["default", "fnp"])
def test_zero_detections_give_an_empty_well_formed_table(camera, points, preset):
    props = lift_frame(points, (camera,), detections("f", []), GBSConfig(preset=preset))
    assert props.num_rows == 0 and props.schema.equals(PROPOSALS)


@pytest.mark.parametrize("preset", ["default", "fnp"])
def test_box_outside_the_image_is_not_lifted(camera, points, preset):
    outside = np.array([1400.0, 100.0, 1500.0, 200.0])
    props = lift_frame(points, (camera,), detections("f", [("CAM", outside, "car", 0.9)]), GBSConfig(preset=preset))
    assert props.num_rows == 0 and props.schema.equals(PROPOSALS)


@pytest.mark.parametrize("preset", ["default", "fnp"])
def test_output_rows(camera, points, preset):
    props = lift_frame(points, (camera,), detections("f", [("CAM", rect_of(CAR, camera), "car", 0.9)]), GBSConfig(preset=preset))
    assert props.schema.equals(PROPOSALS)
    d = props.to_pydict()
    assert d["proposal_id"] == ["f:CAM:0:gbs"] and d["frame_id"] == ["f"] and d["det_id"] == ["f:CAM:0"]
    assert d["camera"] == ["CAM"] and d["class_name"] == ["car"] and d["score_2d"] == [pytest.approx(0.9)]
    assert d["num_points"] == count_points_in_boxes(points[:, :3], table_boxes(props)).tolist()


def test_points_without_any_return_in_the_box(camera):
    pts = simulate_lidar(np.zeros((0, 7)), fov_deg=(-25.0, -2.0))
    sky = np.array([600.0, 10.0, 660.0, 60.0])
    dets = detections("f", [("CAM", sky, "car", 0.9)])
    assert lift_frame(pts, (camera,), dets, GBSConfig(preset="fnp")).num_rows == 0
    kept = lift_frame(pts, (camera,), dets, GBSConfig())
    assert kept.num_rows == 1 and kept.column("score")[0].as_py() < 0.9 * 0.31


def test_bad_detections_raise(camera, points):
    rect = rect_of(CAR, camera)
    with pytest.raises(DataError, match="NaN"):
        lift_frame(points, (camera,), detections("f", [("CAM", np.array([np.nan, 0, 10, 10]), "car", 0.9)]), GBSConfig())
    with pytest.raises(DataError, match="x2 < x1"):
        lift_frame(points, (camera,), detections("f", [("CAM", rect[[2, 1, 0, 3]], "car", 0.9)]), GBSConfig())
    with pytest.raises(DataError, match="cameras"):
        lift_frame(points, (camera,), detections("f", [("CAM_BACK", rect, "car", 0.9)]), GBSConfig())
    with pytest.raises(ConfigError, match="size_priors"):
        lift_frame(points, (camera,), detections("f", [("CAM", rect, "car", 0.9)]), GBSConfig(size_priors={"bus": (11, 2.5, 3)}))
    with pytest.raises(SchemaError, match="columns"):
        lift_frame(points, (camera,), pa.table({"camera": ["CAM"]}), GBSConfig())
    with pytest.raises(DataError, match="shape"):
        lift_frame(points[:, :2], (camera,), detections("f", []), GBSConfig())


def test_presets_and_overrides():
    assert GBSConfig().preset == "default" and GBSConfig().keep_empty
    fnp = GBSConfig(preset="fnp", keep_empty=True, score_threshold=0.2)
    assert fnp.keep_empty and fnp.score_threshold == 0.2 and fnp.nms_2d_iou == 0.4
    with pytest.raises(ValueError):
        GBSConfig(not_a_knob=1)
    with pytest.raises(ValueError):
        GBSConfig(fnp={"num_yaws": 0})


@pytest.mark.parametrize("cfg", [GBSConfig(), GBSConfig(preset="fnp", nms_2d_iou=1.0, keep_empty=True)])
def test_config_survives_a_toml_round_trip(cfg):
    import tomllib

    import tomli_w

    text = tomli_w.dumps(cfg.model_dump(mode="json"))
    assert GBSConfig.model_validate(tomllib.loads(text)) == cfg


def test_stage_runs_a_frame(camera, points, tmp_path):
    path = tmp_path / "sweep.bin"
    points.astype(np.float32).tofile(path)
    frame = Frame("f", "s", 0, str(path), "kitti_bin", (camera,))
    dets = detections("f", [("CAM", rect_of(CAR, camera), "car", 0.9)])
    ctx = FrameContext("f", frame, GBSConfig(), load_config(), {"ingest": pa.table({}), "detect2d": dets}, {})
    props = gbs_stage.STAGE.run_frame(ctx)
    assert props.num_rows == 1 and props.schema.equals(PROPOSALS)
    assert gbs_stage.STAGE.name == "gbs" and gbs_stage.STAGE.inputs == ("ingest", "detect2d")
    assert gbs_stage.STAGE.config_type is GBSConfig and gbs_stage.STAGE.schema.equals(PROPOSALS)
