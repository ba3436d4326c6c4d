"""SIGKILL the driver in the middle of the slowest registered stage; the rerun resumes and ends
identical to an uninterrupted run. (tests/runtime/test_resume.py does this for ingest, serially.)

On a cluster the killed driver's running tasks are orphaned but keep going and may still write
their shard; the test waits until no worker executes anything before it counts the finished shards,
so the rerun's "reused / computed" line is exact.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import time

import pytest

from labelfactory.store.manifest import read_records
from tests.distributed import faults as fault_hooks
from tests.distributed.cluster import process_env
from tests.distributed.faults import Faults
from tests.distributed.pipeline import (SLOW_STAGE, assert_no_duplicates, assert_same_rows, closure, finished_shards, temp_leftovers,
                                        write_config)

pytestmark = pytest.mark.distributed
FRAME_DELAY_S = 0.25  # per frame of SLOW_STAGE, so the stage is long enough to be interrupted


def driver_cmd(*args: str) -> list[str]:
    """``labelfactory ...`` in a process with the fault hooks installed (serial runs execute stage code here)."""
    import sys

    code = "from tests.distributed import faults; faults.install(); from labelfactory.cli import main; main()"
    return [sys.executable, "-c", code, *args]


@pytest.mark.parametrize("where", ["serial", "cluster"])
def test_driver_sigkill_mid_stage_then_rerun_matches_uninterrupted(where, request, reference, frame_ids, tiny_dataset, tmp_path):
    if where == "cluster":
        c, faults = request.getfixturevalue("cluster")
        extra = ["--scheduler", c.address]
    else:
        c, faults, extra = None, Faults(tmp_path / "plan.json", tmp_path / "faults"), []
    faults.plan(SLOW_STAGE, "slow", seconds=FRAME_DELAY_S)
    env = process_env({fault_hooks.PLAN_ENV: str(faults.plan_path)})
    run_dir = tmp_path / "run"
    cfg = write_config(tmp_path / "run.toml", run_dir, tiny_dataset, shard_size=1)
    cmd = driver_cmd("run", "--config", str(cfg), "--until", SLOW_STAGE, *extra)
    stage_dir, total = run_dir / SLOW_STAGE, len(frame_ids)

    for _ in range(3):
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and proc.poll() is None and len(read_records(stage_dir)) < 2:
                time.sleep(0.01)
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
        if c is not None:
            c.wait_for(c.idle, what="the killed driver's orphaned tasks to finish")
        done = finished_shards(stage_dir)
        if 0 < done < total:
            break
        shutil.rmtree(run_dir, ignore_errors=True)
    else:
        pytest.fail(f"could not kill the driver in the middle of {SLOW_STAGE}")

    faults.clear()  # the rerun at full speed
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    assert f"{SLOW_STAGE}: {total} shard(s), {done} reused, {total - done} computed" in out.stderr
    stages = closure(SLOW_STAGE)
    assert_same_rows(run_dir, reference, stages)
    for stage in stages:
        assert_no_duplicates(run_dir, stage, frame_ids)
    assert not temp_leftovers(run_dir), "no temp files may survive the rerun"


def test_second_driver_on_the_same_run_is_refused_while_the_first_runs(frame_ids, tiny_dataset, tmp_path):
    faults = Faults(tmp_path / "plan.json", tmp_path / "faults")
    faults.plan(SLOW_STAGE, "slow", seconds=1.0)  # the first run must outlast the second's start-up on a loaded machine
    env = process_env({fault_hooks.PLAN_ENV: str(faults.plan_path)})
    run_dir = tmp_path / "run"
    cfg = write_config(tmp_path / "run.toml", run_dir, tiny_dataset, shard_size=4)
    cmd = driver_cmd("run", "--config", str(cfg), "--until", SLOW_STAGE)
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and first.poll() is None and not faults.calls():
            time.sleep(0.01)
        assert first.poll() is None, "the first run ended before the second started"
        second = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)
        _, first_err = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait(timeout=30)
    assert second.returncode == 1 and "another labelfactory run is using this run directory" in second.stderr
    assert str(run_dir) in second.stderr and "fix:" in second.stderr
    assert first.returncode == 0, first_err
    assert sorted(f for _, f in faults.calls()) == sorted(frame_ids), "the refused run ran no stage code"
