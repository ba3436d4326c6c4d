"""``dataset.max_range``: the range beyond which LiDAR points are corrupt returns. Ingest drops
them and records, per frame, how many (``points_dropped``) and at what range (``max_range``, which
every later reader of the frame's points applies); ``run`` and ``status`` say how many in one line.
At its default the key leaves every cache key as it was."""

from __future__ import annotations

import numpy as np
import pytest

from labelfactory.config import load_config, stage_config_hash
from labelfactory.data.rows import frame_from_row
from labelfactory.store.shards import read_stage
from tests.distributed.pipeline import invoke, set_args

#: ``stage_config_hash(cfg, "ingest", ("dataset",))`` of these overrides at 066224f, before the key existed.
HEAD_INGEST_HASHES = {
    (): "77b2d343fb1a7a57231945908a1dac9cd55576d352a4e82a1fd7d56c822eaaa3",
    ('dataset.kind="nuscenes-info"', 'dataset.root="data/x"'):
        "f37d8847012e9de4e6739aadd0652f1368c89cf8d1679835f981e8a38b399853",
    ('dataset.kind="kitti"', 'dataset.root="data/k"'): "08c521dd5407713b174b87eb7a5e4958e40a39f9554ce1b9e7c6725135e4ed85",
}


@pytest.mark.parametrize("overrides", list(HEAD_INGEST_HASHES), ids=["default", "nuscenes-info", "kitti"])
def test_the_default_range_keeps_the_ingest_cache_key(overrides):
    cfg = load_config(None, list(overrides))
    assert cfg.dataset.max_range == 1000.0
    assert stage_config_hash(cfg, "ingest", ("dataset",)) == HEAD_INGEST_HASHES[overrides]
    other = load_config(None, [*overrides, "dataset.max_range=150"])
    assert stage_config_hash(other, "ingest", ("dataset",)) != HEAD_INGEST_HASHES[overrides]


def test_a_range_must_be_positive():
    from labelfactory.errors import ConfigError

    with pytest.raises(ConfigError, match="dataset.max_range"):
        load_config(None, ["dataset.max_range=0"])


def _file_points(row: dict) -> np.ndarray:
    return np.fromfile(row["lidar_path"], dtype=np.float32).reshape(-1, 5)


def test_a_configured_range_is_applied_by_ingest_and_every_reader(dataset, tmp_path):
    """At a range inside the sweeps, ingest counts the points beyond it per frame, the rows carry
    the range so a frame rebuilt from them reads the same points, and run and status print the total."""
    rng = np.linalg.norm(dataset.points(0)[:, :3].astype(np.float64), axis=1)
    limit = float(np.round(np.quantile(rng, 0.8), 1))
    run = tmp_path / "run"
    args = [*set_args(run, dataset.root, shard_size=2), "--set", f"dataset.max_range={limit}"]
    result = invoke("run", *args, "--until", "ingest")
    assert result.exit_code == 0, result.output
    rows = read_stage(run / "ingest").to_pylist()
    total = 0
    for row in rows:
        pts = _file_points(row)
        far = int((np.linalg.norm(pts[:, :3].astype(np.float64), axis=1) > limit).sum())
        assert (row["points_dropped"], row["num_points"], row["max_range"]) == (far, len(pts) - far, limit)
        frame = frame_from_row(row)
        assert frame.max_range == limit and frame.points().shape[0] == row["num_points"]
        total += far
    assert total > 0
    line = f"ingest: dropped {total} (beyond {limit:g} m: lidar points {total})"
    assert line in result.output, result.output
    status = invoke("status", *args)
    assert status.exit_code == 0 and line in status.output, status.output


def test_at_the_default_range_nothing_is_dropped_or_said(dataset, tmp_path):
    run = tmp_path / "run"
    result = invoke("run", *set_args(run, dataset.root, shard_size=2), "--until", "ingest")
    assert result.exit_code == 0, result.output
    rows = read_stage(run / "ingest").to_pylist()
    assert {(r["points_dropped"], r["max_range"]) for r in rows} == {(0, 1000.0)}
    assert "lidar points" not in result.output
