"""A worker dies in the middle of a stage: the stage finishes on the survivor, no row lost or doubled."""

from __future__ import annotations

import subprocess

import pytest

from labelfactory.store.manifest import read_records
from tests.distributed.cluster import process_env
from tests.distributed.pipeline import SLOW_STAGE, assert_no_duplicates, assert_same_rows, cli, closure, temp_leftovers, write_config

pytestmark = pytest.mark.distributed
SHARD_SIZE = 2


def test_worker_killed_mid_shard_is_replaced_by_the_survivor(cluster, reference, frame_ids, tiny_dataset, tmp_path):
    c, faults = cluster
    # the second frame of the middle shard hangs on whichever worker reaches it first
    victim_frame = frame_ids[(len(frame_ids) // SHARD_SIZE // 2) * SHARD_SIZE + 1]
    faults.plan(SLOW_STAGE, "hang", frame=victim_frame, seconds=90.0)
    run_dir = tmp_path / "run"
    cfg = write_config(tmp_path / "run.toml", run_dir, tiny_dataset, shard_size=SHARD_SIZE)
    stages = closure(SLOW_STAGE)

    driver = subprocess.Popen(cli("run", "--config", str(cfg), "--until", SLOW_STAGE, "--scheduler", c.address),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=process_env())
    try:
        c.wait_for(lambda: faults.hang_pid() is not None or driver.poll() is not None, what="the hanging frame", timeout=60)
        pid = faults.hang_pid()
        assert pid is not None, f"driver ended before the fault fired:\n{driver.communicate()[1]}"
        victim = c.worker_pids()[pid]  # the hanging process is one of our workers
        done_before = len(read_records(run_dir / SLOW_STAGE))
        c.kill(victim)
        _, err = driver.communicate(timeout=120)
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait(timeout=30)
    assert driver.returncode == 0, f"{err}\n{c.logs()}"

    total = -(-len(frame_ids) // SHARD_SIZE)
    assert done_before < total, "the worker must die before the stage is complete"
    assert f"{SLOW_STAGE}: {total} shard(s), 0 reused, {total} computed" in err
    assert victim not in c.worker_names()  # really gone: the survivor did the rest
    attempts = [f for _, f in faults.calls() if f == victim_frame]
    assert len(attempts) == 2, f"the victim frame ran {len(attempts)} times, expected the lost attempt + one retry"
    assert_same_rows(run_dir, reference, stages)
    for stage in stages:
        assert_no_duplicates(run_dir, stage, frame_ids)
    assert not temp_leftovers(run_dir)
