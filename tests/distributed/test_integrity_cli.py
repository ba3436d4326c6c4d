"""A finished shard is damaged on disk: ``labelfactory status`` shows exactly it stale (and the shard
of each downstream stage waiting on it), and ``labelfactory run`` recomputes only it. Runs go up
to SLOW_STAGE; the cluster parity test repeats one case over the whole DAG, fit stages included.
(tests/runtime/test_runner.py checks recomputation at the Runner level, for ingest.)"""

from __future__ import annotations

import shutil

import pytest

from labelfactory.config import load_config
from labelfactory.errors import LabelFactoryError
from labelfactory.runtime.executor import SerialExecutor
from labelfactory.runtime.runner import Runner
from tests.distributed.pipeline import MAP_STAGES, SLOW_STAGE, STAGES, assert_same_rows, closure, invoke, overrides, status_rows, write_config

SHARDS = 3  # 12 frames, shard size 4
RUN_STAGES = closure(SLOW_STAGE)
VICTIM_SHARD = "00001"


def _flip_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])


def _foreign(path):
    """Another stage's shard of the same index copied over this one."""
    other = next(s for s in RUN_STAGES if s != path.parent.name)
    shutil.copyfile(path.parent.parent / other / path.name, path)


def _garble_record(path):
    (path.parent / "_manifest" / f"{VICTIM_SHARD}.json").write_text("{not json")


def _drop_record(path):
    (path.parent / "_manifest" / f"{VICTIM_SHARD}.json").unlink()


CASES = {
    "flipped-byte": (_flip_byte, "file changed on disk"),
    "truncated": (_truncate, "file changed on disk"),
    "foreign-shard": (_foreign, "file changed on disk"),
    "garbled-record": (_garble_record, "missing"),
    "missing-record": (_drop_record, "missing"),
}
VICTIMS = [("ingest", "truncated"), *[(MAP_STAGES[1], c) for c in CASES]]  # MAP_STAGES[1]: detect2d


def _downstream(stage: str) -> set[str]:
    out = set()
    for name in RUN_STAGES:
        if stage in STAGES[name].inputs or out & set(STAGES[name].inputs):
            out.add(name)
    return out


@pytest.fixture
def finished_run(reference, tiny_dataset, tmp_path):
    run_dir = tmp_path / "run"
    cfg = write_config(tmp_path / "run.toml", run_dir, tiny_dataset, shard_size=4)
    result = invoke("run", "--config", str(cfg), "--until", SLOW_STAGE)
    assert result.exit_code == 0, result.output
    return cfg, run_dir


@pytest.mark.parametrize("stage,case", VICTIMS, ids=[f"{s}-{c}" for s, c in VICTIMS])
def test_status_shows_the_damaged_shard_stale_and_run_recomputes_only_it(stage, case, finished_run, reference):
    cfg, run_dir = finished_run
    damage, reason = CASES[case]
    damage(run_dir / stage / f"part-{VICTIM_SHARD}.parquet")

    status = invoke("status", "--config", str(cfg))
    assert status.exit_code == 0, status.output
    rows = status_rows(status.stdout)
    waiting = _downstream(stage)
    for name in RUN_STAGES:
        row = rows[name]
        if name == stage:
            assert (row["done"], row["stale"], row["why stale"]) == (str(SHARDS - 1), "1", reason), row
        elif name in waiting:
            assert (row["stale"], row["why stale"]) == ("1", "upstream not ready"), (name, row)
        else:
            assert (row["stale"], row["why stale"]) == ("0", ""), (name, row)

    outputs = invoke("run", "--config", str(cfg), "--until", SLOW_STAGE).output
    assert f"{stage}: {SHARDS} shard(s), {SHARDS - 1} reused, 1 computed" in outputs
    for name in waiting:  # the recomputed shard is byte-identical, so nothing downstream reruns
        assert f"{name}: {SHARDS} shard(s), {SHARDS} reused, 0 computed" in outputs, name
    after = status_rows(invoke("status", "--config", str(cfg)).stdout)
    assert all(after[name]["stale"] == "0" for name in RUN_STAGES)
    assert_same_rows(run_dir, reference, RUN_STAGES)


def test_shard_log_lines_name_their_stage(tiny_dataset, tmp_path):
    cfg = write_config(tmp_path / "run.toml", tmp_path / "run", tiny_dataset, shard_size=4)
    result = invoke("run", "--config", str(cfg), "--until", "ingest")
    assert result.exit_code == 0
    assert "[ingest] shard 1/3 done" in result.output


class _ShardChangedMidRun(SerialExecutor):
    """Damages one ingest shard right after ingest finishes, as a concurrent writer would (e.g. an
    orphaned task of a killed driver still running on a cluster, finishing after the rerun's)."""

    def __init__(self, run_dir):
        super().__init__(retries=0)
        self.run_dir = run_dir

    def run(self, fn, tasks, keys, resources=None):
        yield from super().run(fn, tasks, keys, resources)
        if tasks and tasks[0].stage == "ingest":
            _flip_byte(self.run_dir / "ingest" / f"part-{VICTIM_SHARD}.parquet")


def test_upstream_shard_changed_during_the_run_is_a_clear_error(tiny_dataset, tmp_path):
    run_dir = tmp_path / "run"
    runner = Runner(load_config(None, overrides(run_dir, tiny_dataset)), executor=_ShardChangedMidRun(run_dir))
    with pytest.raises(LabelFactoryError, match=f"ingest.*{VICTIM_SHARD}|{VICTIM_SHARD}.*ingest"):
        runner.run(until=MAP_STAGES[1])



def _stage_after_an_unrelated_branch() -> str | None:
    """A registered stage X with some stage registered before it that X does not need."""
    from tests.distributed.pipeline import closure

    names = list(STAGES)
    for i, name in enumerate(names):
        if any(n not in closure(name) for n in names[:i]):
            return name
    return None


@pytest.mark.skipif(_stage_after_an_unrelated_branch() is None, reason="the DAG is a chain")
@pytest.mark.parametrize("how", ["until", "stage-command"])
def test_selecting_a_stage_after_an_unrelated_branch_runs_it(how, tiny_dataset, tmp_path):
    target = _stage_after_an_unrelated_branch()
    cfg = write_config(tmp_path / "run.toml", tmp_path / "run", tiny_dataset, shard_size=4)
    if how == "until":
        result = invoke("run", "--config", str(cfg), "--until", target)
    else:
        from tests.distributed.pipeline import closure

        for upstream in closure(target)[:-1]:
            assert invoke(upstream, "--config", str(cfg)).exit_code == 0
        result = invoke(target, "--config", str(cfg))
    assert result.exit_code == 0, result.output
    assert f"{target}: {SHARDS} shard(s), 0 reused, {SHARDS} computed" in result.output
    assert (tmp_path / "run" / target / "_SUCCESS").exists()
