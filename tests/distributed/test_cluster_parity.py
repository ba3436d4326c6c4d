"""``labelfactory run --scheduler tcp://127.0.0.1:PORT`` on a real two-worker cluster equals a serial run.

The whole registered DAG runs (fit stages at two optimizer steps): map shards on the workers, fit
stages in the driver. Then one detect2d shard is damaged: ``status`` shows it and everything
downstream waiting, and a second cluster run recomputes that one shard and reuses everything else,
fit artifacts included (the recomputed shard is byte-identical).
"""

from __future__ import annotations

import subprocess

import pytest

from labelfactory.store.manifest import read_records
from tests.distributed.cluster import process_env
from tests.distributed.pipeline import (FIT_STAGES, MAP_STAGES, SLOW_STAGE, STAGES, assert_no_duplicates, assert_same_rows,
                                        cli, closure, status_rows, temp_leftovers, write_config)

pytestmark = pytest.mark.distributed
SHARD_SIZE = 3  # another partition than the reference's 4


def _downstream(stage: str) -> set[str]:
    out: set[str] = set()
    for name, st in STAGES.items():
        if stage in st.inputs or out & set(st.inputs):
            out.add(name)
    return out


def test_cluster_run_equals_serial_run_row_for_row(cluster, full_reference, frame_ids, tiny_dataset, tmp_path):
    c, faults = cluster
    faults.plan(SLOW_STAGE, "slow", seconds=0.0)  # no delay: only logs which process ran each frame
    run_dir = tmp_path / "run"
    cfg = write_config(tmp_path / "run.toml", run_dir, tiny_dataset, shard_size=SHARD_SIZE)
    run = cli("run", "--config", str(cfg), "--scheduler", c.address)
    out = subprocess.run(run, capture_output=True, text=True, timeout=240, env=process_env())
    assert out.returncode == 0, f"{out.stderr}\n{c.logs()}"
    assert "Traceback" not in out.stderr

    shards = -(-len(frame_ids) // SHARD_SIZE)
    scenes = len(set(full_reference["ingest"].column("scene_id").to_pylist()))

    def tasks_of(stage: str) -> int:
        """Shards of a sharded stage: one per frame group, one per scene for scene stages, one artifact."""
        return {"fit": 1, "scene": scenes}.get(STAGES[stage].kind, shards)

    assert_same_rows(run_dir, full_reference, MAP_STAGES)
    for stage in MAP_STAGES:
        assert_no_duplicates(run_dir, stage, frame_ids)
        assert len(read_records(run_dir / stage)) == tasks_of(stage), stage
    for stage in FIT_STAGES:
        assert (run_dir / stage / "artifact").is_dir()
    assert not temp_leftovers(run_dir)
    # the work was really spread: both worker processes ran frames of the stage, each frame once
    ran = faults.calls()
    assert sorted(f for _, f in ran) == sorted(frame_ids)
    assert {pid for pid, _ in ran} == set(c.worker_pids())

    # one damaged shard: status names it, the rerun recomputes only it
    victim = MAP_STAGES[1]
    path = run_dir / victim / "part-00001.parquet"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    status = subprocess.run(cli("status", "--config", str(cfg)), capture_output=True, text=True, timeout=60,
                            env=process_env({"COLUMNS": "200"}))
    assert status.returncode == 0, status.stderr
    rows = status_rows(status.stdout)
    waiting = _downstream(victim)
    for name, row in rows.items():
        # behind a fit stage that waits, every shard waits; otherwise only the damaged shard's index
        behind_fit = any(STAGES[m].kind == "fit" and m in waiting for m in closure(name))
        if name == victim:
            expected = ("1", "file changed on disk")
        elif name in waiting:
            expected = (row["total"] if behind_fit or STAGES[name].kind == "fit" else "1", "upstream not ready")
        else:
            expected = ("0", "")
        assert (row["stale"], row["why stale"]) == expected, (name, row)

    again = subprocess.run(run, capture_output=True, text=True, timeout=240, env=process_env())
    assert again.returncode == 0, again.stderr
    assert f"{victim}: {shards} shard(s), {shards - 1} reused, 1 computed" in again.stderr
    for name in waiting:
        total = tasks_of(name)
        assert f"{name}: {total} shard(s), {total} reused, 0 computed" in again.stderr, name
    assert_same_rows(run_dir, full_reference, MAP_STAGES)

