"""Multi-sweep LiDAR (``dataset.sweeps``): equal to the devkit's ``from_file_multisweep`` math on
the real calibration tables, carried through the frame index, and off (as before) at 1."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from labelfactory.config import load_config, stage_config_hash
from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.data.frame import load_points
from labelfactory.data.nuscenes import NuScenesAdapter
from labelfactory.data.rows import frame_from_row, frame_to_row, frames_table
from labelfactory.data.sweeps import Sweep, accumulate, remove_close
from labelfactory.errors import ConfigError, DataError
from tests.data.data_fixture_paths import KITTI
from tests.data.sweep_tables import devkit_multisweep


def _adapter(built, sweeps: int) -> NuScenesAdapter:
    return make_adapter(DatasetConfig(kind="nuscenes", root=str(built.root), version=built.version, sweeps=sweeps))


@pytest.mark.parametrize("nsweeps", [2, 4, 10])
def test_points_equal_the_devkit_multisweep(swept, nsweeps):
    frame = _adapter(swept, nsweeps).load(swept.samples[1])
    points, lag = frame.points_and_lag()
    ref, times = devkit_multisweep(swept.root, swept.version, swept.samples[1], nsweeps)
    # 10 asks for more than the chain holds: 3 sweeps and the previous keyframe, then prev is empty
    assert len(frame.sweeps) == min(nsweeps - 1, 4)
    assert points.dtype == np.float32 and points.shape == (ref.shape[1], 5)
    np.testing.assert_allclose(points[:, :4], ref.T, rtol=0, atol=1e-6)
    np.testing.assert_allclose(lag, times[0], rtol=0, atol=1e-6)
    assert lag[0] == 0.0 and lag.max() > 0.05 * (nsweeps > 2)
    np.testing.assert_array_equal(frame.points(), points)


def test_the_sweeps_move_with_their_own_pose_and_calibration(swept):
    """Equality above is not the identity: a sweep's points in the keyframe frame differ from its file."""
    frame = _adapter(swept, 4).load(swept.samples[1])
    last = frame.sweeps[-1]
    raw = remove_close(load_points(last.lidar_path, "nuscenes_bin"))
    points, lag = frame.points_and_lag()
    moved = points[lag == lag.max()]
    assert moved.shape == raw.shape
    shift = np.linalg.norm(moved[:, :3] - raw[:, :3], axis=1)
    assert np.median(shift) > 0.5  # the ego drove 1.2 m and turned since this sweep
    np.testing.assert_array_equal(moved[:, 3:], raw[:, 3:])  # intensity and ring kept


def test_remove_close_is_the_devkit_square_before_the_transform(swept):
    frame = _adapter(swept, 2).load(swept.samples[1])
    raw = load_points(frame.sweeps[0].lidar_path, "nuscenes_bin")
    close = (np.abs(raw[:, 0]) < 1.0) & (np.abs(raw[:, 1]) < 1.0)
    assert close.sum() >= 40
    points, lag = frame.points_and_lag()
    assert (lag > 0).sum() == raw.shape[0] - close.sum()


def test_one_sweep_reads_the_keyframe_file_as_before(swept):
    frame = _adapter(swept, 1).load(swept.samples[1])
    assert frame.nsweeps == 1 and frame.sweeps == ()
    raw = load_points(frame.lidar_path, "nuscenes_bin")
    np.testing.assert_array_equal(frame.points(), raw)  # no remove_close, no sweep
    points, lag = frame.points_and_lag()
    np.testing.assert_array_equal(points, raw)
    assert lag.shape == (raw.shape[0],) and not lag.any()


def test_start_of_a_scene_has_fewer_sweeps(swept):
    """The first keyframe's ``prev`` is empty: the devkit then accumulates the keyframe alone."""
    frame = _adapter(swept, 10).load(swept.samples[0])
    assert frame.sweeps == ()
    points, lag = frame.points_and_lag()
    ref, times = devkit_multisweep(swept.root, swept.version, swept.samples[0], 10)
    np.testing.assert_allclose(points[:, :4], ref.T, rtol=0, atol=1e-6)
    assert not lag.any() and points.shape[0] < load_points(frame.lidar_path, "nuscenes_bin").shape[0]


def test_the_frame_index_row_carries_the_sweeps(swept):
    """Workers rebuild the frame from its ingest row: same sweeps, same points, no table read."""
    frame = _adapter(swept, 4).load(swept.samples[1])
    row = frames_table([frame_to_row(frame, 1)]).to_pylist()[0]
    again = frame_from_row(row)
    assert again.nsweeps == 4 and [s.lidar_path for s in again.sweeps] == [s.lidar_path for s in frame.sweeps]
    for a, b in zip(again.sweeps, frame.sweeps):
        assert a.timestamp == b.timestamp
        np.testing.assert_array_equal(a.sweep2lidar, b.sweep2lidar)
    for a, b in zip(again.points_and_lag(), frame.points_and_lag()):
        np.testing.assert_array_equal(a, b)
    single = frame_from_row(frames_table([frame_to_row(_adapter(swept, 1).load(swept.samples[1]), 1)]).to_pylist()[0])
    assert single.nsweeps == 1 and single.sweeps == ()


def test_fingerprint_covers_the_sweep_files_only_when_read(swept):
    one, four = _adapter(swept, 1), _adapter(swept, 4)
    before = (one.fingerprint(swept.samples[1]), four.fingerprint(swept.samples[1]))
    path = four.load(swept.samples[1]).sweeps[0].lidar_path
    pts = np.fromfile(path, dtype=np.float32)
    try:
        pts[:-5].tofile(path)  # one point fewer: another size
        after = (one.fingerprint(swept.samples[1]), four.fingerprint(swept.samples[1]))
    finally:
        pts.tofile(path)
    assert after[0] == before[0] and after[1] != before[1]


def test_accumulate_transforms_xyz_and_stamps_the_lag():
    key = np.array([[5.0, 0.0, 0.0, 10.0, 1.0], [0.5, 0.5, 0.0, 20.0, 2.0]], dtype=np.float32)
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    T[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # 90 degrees about z
    past = np.array([[2.0, 0.0, 0.0, 30.0, 3.0], [0.0, -0.9, 0.0, 40.0, 4.0]], dtype=np.float32)
    points, lag = accumulate(key, 1_000_000, [Sweep("s.bin", 950_000, T)], [past])
    np.testing.assert_array_equal(points, np.array([[5, 0, 0, 10, 1], [1, 4, 3, 30, 3]], dtype=np.float32))
    np.testing.assert_allclose(lag, [0.0, 0.05], atol=1e-12)


def test_sweeps_at_their_default_leave_the_cache_key_as_it_was():
    base = load_config(None, ['dataset.kind="nuscenes"', 'dataset.root="x"'])
    same = load_config(None, ['dataset.kind="nuscenes"', 'dataset.root="x"', "dataset.sweeps=1"])
    ten = load_config(None, ['dataset.kind="nuscenes"', 'dataset.root="x"', "dataset.sweeps=10"])
    assert "sweeps" not in base.dataset.hash_view() and base.dataset.sweeps == 1
    key = [stage_config_hash(c, "ingest", ("dataset",)) for c in (base, same, ten)]
    assert key[0] == key[1] != key[2]


def test_sweeps_must_be_positive_and_a_kind_without_sweeps_refuses_more_than_one():
    with pytest.raises(ValueError, match="sweeps"):
        DatasetConfig(kind="nuscenes", root="x", sweeps=0)
    with pytest.raises(ConfigError, match="kitti.*no past LiDAR sweeps") as err:
        make_adapter(DatasetConfig(kind="kitti", root=str(KITTI), sweeps=2))
    assert err.value.where == "dataset.sweeps" and "dataset.sweeps = 1" in err.value.fix
    assert make_adapter(DatasetConfig(kind="kitti", root=str(KITTI), sweeps=1)).list_frames()


def test_ingest_records_the_sweeps_in_the_frame_index(swept, tmp_path):
    from labelfactory.runtime.runner import Runner
    from labelfactory.store.shards import read_stage

    cfg = load_config(None, [f'run.dir="{tmp_path / "run"}"', 'dataset.kind="nuscenes"', f'dataset.root="{swept.root}"',
                             f'dataset.version="{swept.version}"', "dataset.sweeps=4"])
    runner = Runner(cfg)
    try:
        runner.run(until="ingest")
    finally:
        runner.close()
    rows = {r["frame_id"]: r for r in read_stage(tmp_path / "run" / "ingest").to_pylist()}
    row = rows[swept.samples[1]]
    assert row["nsweeps"] == 4 and len(row["sweeps"]) == 3 and rows[swept.samples[0]]["sweeps"] == []
    frame = _adapter(swept, 4).load(swept.samples[1])
    assert [s["lidar_path"] for s in row["sweeps"]] == [s.lidar_path for s in frame.sweeps]
    for a, b in zip(frame_from_row(row).points_and_lag(), frame.points_and_lag()):
        np.testing.assert_array_equal(a, b)


def test_a_frame_refuses_a_sweep_count_below_one_or_more_past_sweeps_than_it_allows(swept):
    frame = _adapter(swept, 4).load(swept.samples[1])
    with pytest.raises(DataError, match="dataset.sweeps must be >= 1") as err:
        replace(frame, nsweeps=0, sweeps=())
    assert "dataset.sweeps = 1" in err.value.fix
    with pytest.raises(DataError, match="frame holds 3 past sweeps, dataset.sweeps = 2 allows 1"):
        replace(frame, nsweeps=2)
