"""A task raises for one frame: with ``--on-error skip`` it is recorded in ``_failures.parquet``
(stage, frame id, message), every other frame completes and the exit code is 3 (partial); with
the default ``fail`` the run exits 1 naming the frame and the failing shard is not written."""

from __future__ import annotations

import subprocess

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from labelfactory.store.manifest import read_records
from labelfactory.store.shards import read_stage
from tests.distributed import faults as fault_hooks
from tests.distributed.cluster import process_env
from tests.distributed.faults import Faults
from tests.distributed.pipeline import SLOW_STAGE, cli, closure, invoke, status_rows, write_config
from tests.tables import tables_equal

SHARD_SIZE = 4


def _without(table: pa.Table, frame: str) -> pa.Table:
    return table.filter(pc.not_equal(table["frame_id"], frame))


def _run(where: str, cluster, faults: Faults, cfg, *args: str) -> tuple[int, str]:
    """``labelfactory run --config CFG --until SLOW_STAGE ARGS`` serially in this process, or on the cluster."""
    argv = ["run", "--config", str(cfg), "--until", SLOW_STAGE, *args]
    if where == "serial":
        with fault_hooks.installed(faults.plan_path):
            result = invoke(*argv)
        return result.exit_code, result.output
    out = subprocess.run(cli(*argv, "--scheduler", cluster.address), capture_output=True, text=True, timeout=120,
                         env=process_env())
    return out.returncode, out.stderr


def _setup(where, request, tmp_path):
    if where == "cluster":
        return request.getfixturevalue("cluster")
    return None, Faults(tmp_path / "plan.json", tmp_path / "faults")


WHERE = [pytest.param("serial"), pytest.param("cluster", marks=pytest.mark.distributed)]


@pytest.mark.parametrize("where", WHERE)
def test_skip_records_the_frame_and_completes_the_rest(where, request, reference, frame_ids, tiny_dataset, tmp_path):
    cluster, faults = _setup(where, request, tmp_path)
    bad = frame_ids[5]
    faults.plan(SLOW_STAGE, "raise", frame=bad)
    run_dir = tmp_path / "run"
    cfg = write_config(tmp_path / "run.toml", run_dir, tiny_dataset, shard_size=SHARD_SIZE)
    code, err = _run(where, cluster, faults, cfg, "--on-error", "skip")

    assert code == 3, err
    assert "1 frame(s) failed and were skipped" in err and "_failures.parquet" in err
    failures = pq.read_table(run_dir / "_failures.parquet").to_pylist()
    own = [f for f in failures if f["stage"] == SLOW_STAGE]
    assert len(own) == 1 and own[0]["frame_id"] == bad and own[0]["error"] == "ValueError"
    assert f"injected fault on frame {bad}" in own[0]["message"]
    assert own[0]["shard"] == f"{frame_ids.index(bad) // SHARD_SIZE:05d}"
    assert not [f for f in failures if f["stage"] != SLOW_STAGE], "upstream stages had no failure"
    # every other frame, including the bad frame's shard-mates, completed exactly as in a clean run
    for stage in closure(SLOW_STAGE):
        expected = _without(reference[stage], bad) if stage == SLOW_STAGE else reference[stage]
        assert tables_equal(read_stage(run_dir / stage), expected), stage
    assert _counts(faults)[bad] == 1, "a skipped frame is not retried"


def _counts(faults: Faults) -> dict[str, int]:
    out: dict[str, int] = {}
    for _, f in faults.calls():
        out[f] = out.get(f, 0) + 1
    return out


@pytest.mark.parametrize("where", WHERE)
def test_fail_exits_1_names_the_frame_and_writes_no_partial_shard(where, request, frame_ids, tiny_dataset, tmp_path):
    cluster, faults = _setup(where, request, tmp_path)
    bad = frame_ids[5]
    faults.plan(SLOW_STAGE, "raise", frame=bad)
    run_dir = tmp_path / "run"
    cfg = write_config(tmp_path / "run.toml", run_dir, tiny_dataset, shard_size=SHARD_SIZE)
    code, err = _run(where, cluster, faults, cfg)

    assert code == 1, err
    assert f"failed on frame {bad}" in err and "injected fault" in err and "--on-error skip" in err
    bad_shard = f"{frame_ids.index(bad) // SHARD_SIZE:05d}"
    stage_dir = run_dir / SLOW_STAGE
    assert bad_shard not in read_records(stage_dir)
    assert not (stage_dir / f"part-{bad_shard}.parquet").exists()
    failures = pq.read_table(run_dir / "_failures.parquet").to_pylist()
    assert [(f["stage"], f["shard"], f["frame_id"]) for f in failures] == [(SLOW_STAGE, bad_shard, bad)]
    assert not (stage_dir / "_SUCCESS").exists()
    # the failure is not cached: fixing the cause and rerunning completes the stage
    faults.clear()
    code, err = _run(where, cluster, faults, cfg)
    assert code == 0, err
    assert not (run_dir / "_failures.parquet").exists()
    assert sorted(read_records(stage_dir)) == [f"{i:05d}" for i in range(-(-len(frame_ids) // SHARD_SIZE))]


@pytest.mark.distributed
def test_cluster_does_not_retry_bad_input(cluster, frame_ids, tiny_dataset, tmp_path):
    c, faults = cluster
    bad = frame_ids[5]
    faults.plan(SLOW_STAGE, "data-error", frame=bad)
    cfg = write_config(tmp_path / "run.toml", tmp_path / "run", tiny_dataset, shard_size=SHARD_SIZE)
    code, err = _run("cluster", c, faults, cfg)
    assert code == 1 and "injected bad input" in err
    assert _counts(faults)[bad] == 1


def test_rerun_of_a_partial_run_exits_3_and_status_counts_the_frame(frame_ids, tiny_dataset, tmp_path):
    faults = Faults(tmp_path / "plan.json", tmp_path / "faults")
    faults.plan(SLOW_STAGE, "raise", frame=frame_ids[2])
    cfg = write_config(tmp_path / "run.toml", tmp_path / "run", tiny_dataset, shard_size=SHARD_SIZE)
    assert _run("serial", None, faults, cfg, "--on-error", "skip")[0] == 3
    rows = status_rows(invoke("status", "--config", str(cfg)).stdout)
    code, _ = _run("serial", None, faults, cfg, "--on-error", "skip")
    assert (code, rows[SLOW_STAGE]["failed"]) == (3, "1")

