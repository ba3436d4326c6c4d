"""The synthetic generator's 20 Hz LiDAR sweeps (``lidar_sweeps=True``): nuScenes' layout, moving
actors moved, read by the nuscenes adapter exactly as the devkit's multisweep math; off by default,
where the dataset is what it always was."""

from __future__ import annotations

import filecmp
import json

import numpy as np
import pytest

from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.data.synthetic import generate
from labelfactory.data.synthetic.generator import iter_scenes
from labelfactory.data.synthetic.scene import simulate
from labelfactory.data.synthetic.sweeps import SWEEP_DT, sweep_states
from tests.data.sweep_tables import devkit_multisweep

ARGS = {"frames": 3, "scenes": 1, "seed": 4, "width": 64, "height": 36}
VERSION = "v1.0-synthetic"


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth-sweeps")
    return generate(root / "off", **ARGS), generate(root / "on", **ARGS, lidar_sweeps=True)


def _table(root, name):
    return json.loads((root / VERSION / f"{name}.json").read_text())


def test_sweeps_are_non_keyframe_rows_chained_between_the_keyframes(datasets):
    _, on = datasets
    lidar = sorted((sd for sd in _table(on, "sample_data") if "LIDAR_TOP" in sd["filename"]), key=lambda r: r["timestamp"])
    keys = [sd for sd in lidar if sd["is_key_frame"]]
    sweeps = [sd for sd in lidar if not sd["is_key_frame"]]
    assert len(keys) == 3 and len(sweeps) == 2 * 9
    assert all(sd["filename"].startswith("sweeps/LIDAR_TOP/") and (on / sd["filename"]).is_file() for sd in sweeps)
    assert np.all(np.diff([sd["timestamp"] for sd in lidar]) == 50_000)  # 20 Hz
    assert lidar[0]["prev"] == "" and lidar[-1]["next"] == ""
    for older, newer in zip(lidar, lidar[1:]):
        assert older["next"] == newer["token"] and newer["prev"] == older["token"]
    egos = {e["token"] for e in _table(on, "ego_pose")}
    assert all(sd["ego_pose_token"] in egos for sd in sweeps)


def test_off_by_default_and_the_keyframes_do_not_change(datasets):
    off, on = datasets
    assert not (off / "sweeps").exists()
    for sd in _table(off, "sample_data"):
        assert filecmp.cmp(off / sd["filename"], on / sd["filename"], shallow=False)
    for name in ("sample", "sample_annotation", "instance", "calibrated_sensor"):
        assert _table(off, name) == _table(on, name)


def test_moving_actors_move_between_keyframes_and_static_ones_stay():
    _, layout, _ = next(iter_scenes(**{k: ARGS[k] for k in ("frames", "scenes", "seed")}))
    prev, state = simulate(layout)[:2]
    states = list(sweep_states(layout, prev, state))
    assert [j for j, *_ in states] == list(range(1, 10))
    np.testing.assert_allclose([t for _, t, *_ in states], prev.index * 0.5 + SWEEP_DT * np.arange(1, 10))
    moving = np.abs(state.arc - prev.arc) > 1e-6
    assert moving.any() and (~moving).any()
    mid = states[4][3]  # j = 5: half way
    step = np.linalg.norm(state.boxes[:, :2] - prev.boxes[:, :2], axis=1)
    np.testing.assert_allclose(np.linalg.norm(mid[moving, :2] - prev.boxes[moving, :2], axis=1), step[moving] / 2, rtol=0.02)
    np.testing.assert_allclose(mid[~moving], prev.boxes[~moving])


def test_the_adapter_accumulates_the_sweeps_as_the_devkit(datasets):
    _, on = datasets
    adapter = make_adapter(DatasetConfig(kind="nuscenes", root=str(on), version=VERSION, sweeps=10))
    last = adapter.list_frames()[-1]
    frame = adapter.load(last)
    assert len(frame.sweeps) == 9 and all("sweeps/LIDAR_TOP/" in s.lidar_path for s in frame.sweeps)
    points, lag = frame.points_and_lag()
    ref, times = devkit_multisweep(on, VERSION, last, 10)
    np.testing.assert_allclose(points[:, :4], ref.T, rtol=0, atol=1e-6)
    np.testing.assert_allclose(lag, times[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.unique(lag), SWEEP_DT * np.arange(10), atol=1e-6)  # float64 seconds since 1970
