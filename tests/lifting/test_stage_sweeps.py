"""``gbs.sweeps`` / ``discovery.sweeps``: the LiDAR clouds the lifting stages read of a multi-sweep
frame (:meth:`Frame.with_sweeps`): 1 the keyframe alone as with ``dataset.sweeps = 1`` (gbs's
default), k the newest k, unset (discovery's default) all of them; and each stage's key at its
default leaves the config hash alone."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from labelfactory.config import load_config
from labelfactory.data.frame import Frame
from labelfactory.data.sweeps import Sweep
from labelfactory.lifting import DiscoveryConfig, GBSConfig
from labelfactory.runtime.stage import FrameContext
from labelfactory.stages import discovery as discovery_stage
from labelfactory.stages import gbs as gbs_stage
from tests.lifting.scene import box_on_ground, detections, rect_of, simulate_lidar

KEY_TIME = 1_000_000  # microseconds
#: a car 15 m ahead; the past sweeps see it 0.5 m and 1 m farther (it drives towards the sensor)
CAR = box_on_ground(15.0, 2.0, 4.5, 1.85, 1.55, 0.4)
STAGES = {"gbs": (gbs_stage, GBSConfig), "discovery": (discovery_stage, DiscoveryConfig)}


def _cloud(path, dx: float) -> str:
    simulate_lidar((CAR + np.array([dx, 0, 0, 0, 0, 0, 0]))[None]).tofile(path)
    return str(path)


@pytest.fixture
def frames(camera, tmp_path):
    """``(swept, key_only)``: the frame with 2 past sweeps (newest first) and the same keyframe alone."""
    key = _cloud(tmp_path / "key.bin", 0.0)
    past = tuple(Sweep(_cloud(tmp_path / f"sweep{k}.bin", 0.5 * k), KEY_TIME - 50_000 * k, np.eye(4)) for k in (1, 2))
    swept = Frame("f", "s", KEY_TIME, key, "kitti_bin", (camera,), nsweeps=3, sweeps=past)
    return swept, Frame("f", "s", KEY_TIME, key, "kitti_bin", (camera,))


def _run(stage: str, frame: Frame, camera, **section) -> pa.Table:
    module, config_type = STAGES[stage]
    dets = detections("f", [("CAM", rect_of(CAR, camera), "car", 0.9)])
    ctx = FrameContext("f", frame, config_type(**section), load_config(), {"ingest": pa.table({}), "detect2d": dets}, {})
    return module.STAGE.run_frame(ctx)


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_one_sweep_lifts_the_keyframe_alone_as_a_one_sweep_dataset_does(stage, frames, camera):
    swept, key_only = frames
    alone = _run(stage, key_only, camera)
    assert alone.num_rows >= 1
    assert _run(stage, swept, camera, sweeps=1).equals(alone)


def test_gbs_reads_the_keyframe_alone_by_default(frames, camera):
    swept, key_only = frames
    assert _run("gbs", swept, camera).equals(_run("gbs", key_only, camera))


def test_discovery_reads_every_sweep_by_default(frames, camera):
    swept, _ = frames
    assert _run("discovery", swept, camera).equals(_run("discovery", swept, camera, sweeps=3))


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_k_reads_the_newest_k_sweeps(stage, frames, camera):
    swept, key_only = frames
    every = _run(stage, swept, camera, sweeps=3)
    assert max(every.column("num_points").to_pylist()) > max(_run(stage, key_only, camera).column("num_points").to_pylist())
    newest = Frame("f", "s", KEY_TIME, swept.lidar_path, "kitti_bin", swept.cameras, nsweeps=2, sweeps=swept.sweeps[:1])
    assert _run(stage, swept, camera, sweeps=2).equals(_run(stage, newest, camera, sweeps=2))


@pytest.mark.parametrize("stage", ["gbs", "discovery", "teacher", "refine", "teacher_heatmaps"])
def test_the_key_at_its_default_is_not_in_the_cache_key(stage):
    from labelfactory.config import stage_config_hash

    default, set_ = load_config(), load_config(None, [f"{stage}.sweeps=2"])
    assert getattr(default, stage).sweeps == (1 if stage == "gbs" else None)
    assert "sweeps" not in getattr(default, stage).model_dump(mode="json")  # the hash of every run so far
    assert getattr(set_, stage).model_dump(mode="json")["sweeps"] == 2
    assert stage_config_hash(set_, stage, ("classes",)) != stage_config_hash(default, stage, ("classes",))


def test_the_key_refuses_zero():
    from labelfactory.errors import ConfigError

    with pytest.raises(ConfigError, match="gbs.sweeps"):
        load_config(None, ["gbs.sweeps=0"])
