"""LiDAR points at absurd ranges (corrupt returns such as +-1e30 m): dropped at load and counted,
so lifting sees the sweep without them. Before, 150 such points made every GBS proposal of the
frame report 0 points inside (a float cast overflow that surfaced only as a RuntimeWarning)."""

from __future__ import annotations

import logging
import warnings

import numpy as np
import pytest

from labelfactory.data.frame import load_points, read_points
from labelfactory.data.lidar import DEFAULT_MAX_RANGE
from labelfactory.errors import DataError
from tests.badinput.test_dataset_input import same_rows
from tests.distributed.pipeline import SLOW_STAGE, map_stages_of, run_serial


def _far_points(n: int, seed: int = 0) -> np.ndarray:
    """``n`` nuScenes points (5 values) at +-1e30 m and just beyond the default range."""
    rng = np.random.default_rng(seed)
    pts = np.zeros((n, 5), np.float32)
    pts[:, :3] = rng.choice([-1e30, 1e30], size=(n, 3))
    pts[: n // 3, :3] = [DEFAULT_MAX_RANGE * 1.01, 0.0, 0.0]
    pts[:, 3] = 10.0
    return pts


def test_far_points_are_dropped_and_the_run_equals_the_clean_one(dataset, clean, small_dataset, tmp_path, caplog):
    """150 far points appended to frame 2's sweep: every stage up to gbs gives the clean rows (so
    ``num_points`` and every proposal's point count are the clean ones) but for ingest's
    ``points_dropped`` of that frame, ingest logs the count, and no stage raises a numeric
    RuntimeWarning (turned into errors here)."""
    k = 2
    lidar = dataset.lidar(k)
    clean_points = dataset.points(k)
    np.concatenate([clean_points, _far_points(150)]).astype(np.float32).tofile(lidar)
    with warnings.catch_warnings(), caplog.at_level(logging.WARNING):
        warnings.simplefilter("error", RuntimeWarning)
        got = run_serial(tmp_path / "run", dataset.root, shard_size=2, until=SLOW_STAGE)
    dropped = dict(zip(got["ingest"]["frame_id"].to_pylist(), got["ingest"]["points_dropped"].to_pylist()))
    assert dropped == {f: 150 * (f == dataset.frame_ids[k]) for f in dataset.frame_ids}
    got["ingest"], clean = got["ingest"].drop_columns(["points_dropped"]), {**clean, "ingest": clean["ingest"].drop_columns(["points_dropped"])}
    for stage in map_stages_of(SLOW_STAGE):
        assert same_rows(got[stage], clean[stage], dataset.root, small_dataset), stage
    assert f"150 of {len(clean_points) + 150} points lie farther than {DEFAULT_MAX_RANGE:g} m" in caplog.text
    assert dataset.frame_ids[k] in caplog.text and lidar.name in caplog.text


def test_read_points_counts_what_it_drops_and_keeps_the_order(tmp_path):
    near = np.arange(40, dtype=np.float32).reshape(8, 5)
    path = tmp_path / "sweep.pcd.bin"
    mixed = np.concatenate([near[:3], _far_points(4), near[3:]])
    mixed.tofile(path)
    points, dropped = read_points(path, "nuscenes_bin")
    assert dropped == 4
    np.testing.assert_array_equal(points, near)
    np.testing.assert_array_equal(load_points(path, "nuscenes_bin"), near)
    near.tofile(path)
    points, dropped = read_points(path, "nuscenes_bin")
    assert dropped == 0
    np.testing.assert_array_equal(points, near)


def test_a_sweep_with_only_far_points_is_an_error(tmp_path):
    path = tmp_path / "sweep.pcd.bin"
    _far_points(6).tofile(path)
    with pytest.raises(DataError, match="all 6 points lie farther than") as err:
        read_points(path, "nuscenes_bin")
    assert str(path) in str(err.value)


def test_the_whole_pipeline_raises_no_numeric_warning(small_dataset, tmp_path):
    """Every registered stage (fit stages at two steps) on the clean dataset with RuntimeWarnings
    (overflow, invalid value, divide by zero, mean of empty slice) turned into errors."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        got = run_serial(tmp_path / "run", small_dataset, shard_size=2)
    assert got["ingest"].num_rows == 4 and set(got) == set(map_stages_of(None))
