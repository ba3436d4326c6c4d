"""Which registered stages the scale-out and bad-input tests run, and how they compare runs.

The tests follow the registry (``stages/__init__.py``): the end-to-end parity test runs every
registered stage (fit stages with :data:`FAST_TRAINING`, a couple of optimizer steps), the fault
tests interrupt :data:`SLOW_STAGE` (gbs once registered) and run up to it.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa

from labelfactory.stages import all_stages
from labelfactory.store.manifest import read_records
from labelfactory.store.shards import read_stage
from tests.tables import tables_equal

STAGES = all_stages()
#: Stages that write frame shards (source, map and scene kinds), in DAG order; [0] is the source.
MAP_STAGES: tuple[str, ...] = tuple(n for n, s in STAGES.items() if s.sharded)
FIT_STAGES: tuple[str, ...] = tuple(n for n, s in STAGES.items() if s.kind == "fit")
#: The stage the fault tests interrupt and run up to: gbs once registered (the slowest cheap stage).
SLOW_STAGE: str = "gbs" if "gbs" in STAGES else MAP_STAGES[-1]


def _fast_training() -> tuple[str, ...]:
    """``--set`` overrides capping every fit stage at 2 optimizer steps (where its config has ``train.steps``)."""
    out = []
    for name in FIT_STAGES:
        train = STAGES[name].config_type.model_fields.get("train")
        if train is not None and "steps" in getattr(train.annotation, "model_fields", {}):
            out.append(f"{name}.train.steps=2")
    return tuple(out)


FAST_TRAINING: tuple[str, ...] = _fast_training()


def closure(name: str) -> tuple[str, ...]:
    """``name`` and every stage it needs, in DAG order (ingest included)."""
    from labelfactory.runtime.dag import Dag

    return tuple(Dag(STAGES.values()).upstream(name))


def map_stages_of(until: str | None) -> tuple[str, ...]:
    """Map stages a run ``--until until`` (None: the whole DAG) computes."""
    return MAP_STAGES if until is None else tuple(n for n in closure(until) if STAGES[n].sharded)


def dataset_settings(root: Path) -> dict:
    return {"kind": "nuscenes", "root": str(root), "version": "v1.0-synthetic"}


def write_config(path: Path, run_dir: Path, dataset: Path, shard_size: int = 4, **run: object) -> Path:
    """A run config TOML over a synthetic nuScenes-layout dataset, fit stages at :data:`FAST_TRAINING`."""
    import tomli_w

    from labelfactory.config import apply_overrides

    data = apply_overrides({"run": {"dir": str(run_dir), "shard_size": shard_size, **run},
                            "dataset": dataset_settings(dataset)}, list(FAST_TRAINING))
    path.write_text(tomli_w.dumps(data))
    return path


def overrides(run_dir: Path, dataset: Path, shard_size: int = 4) -> list[str]:
    """The same settings as ``--set`` overrides."""
    return [f'run.dir="{run_dir}"', f"run.shard_size={shard_size}", 'dataset.kind="nuscenes"',
            f'dataset.root="{dataset}"', 'dataset.version="v1.0-synthetic"', *FAST_TRAINING]


def set_args(run_dir: Path, dataset: Path, shard_size: int = 4) -> list[str]:
    """:func:`overrides` as CLI arguments."""
    return [arg for item in overrides(run_dir, dataset, shard_size) for arg in ("--set", item)]


def cli(*args: str) -> list[str]:
    import sys

    return [sys.executable, "-m", "labelfactory", *args]


def run_serial(run_dir: Path, dataset: Path, shard_size: int = 4, until: str | None = None) -> dict[str, pa.Table]:
    """An in-process serial run (``until`` None: every stage); returns the rows of each map stage it ran."""
    from labelfactory.config import load_config
    from labelfactory.runtime.runner import Runner

    runner = Runner(load_config(None, overrides(run_dir, dataset, shard_size)))
    try:
        runner.run(until=until)
    finally:
        runner.close()
    return {s: read_stage(run_dir / s) for s in map_stages_of(until)}


def assert_same_rows(run_dir: Path, reference: dict[str, pa.Table], stages: tuple[str, ...] | None = None) -> None:
    """Every stage's finished shards, concatenated in shard order, equal the reference row for row."""
    for stage in stages or tuple(reference):
        got = read_stage(run_dir / stage)
        ref = reference[stage]
        assert got.num_rows == ref.num_rows, f"{stage}: {got.num_rows} rows, reference {ref.num_rows}"
        assert tables_equal(got, ref), f"{stage}: rows differ from the serial run"


def finished_shards(stage_dir: Path) -> int:
    """Shards of a stage that are finished: recorded and renamed into place (a shard's record is
    written just before its file is renamed, so a kill in between leaves a record without a file)."""
    return sum((Path(stage_dir) / rec.file).is_file() for rec in read_records(stage_dir).values())


def assert_no_duplicates(run_dir: Path, stage: str, frames: list[str]) -> None:
    """Each frame belongs to exactly one shard record, and every frame of ``frames`` is covered."""
    covered = [f for rec in read_records(run_dir / stage).values() for f in rec.frames]
    assert sorted(covered) == sorted(frames), f"{stage}: frames covered {len(covered)} vs {len(frames)}"
    shard_files = sorted(p.name for p in (run_dir / stage).glob("part-*.parquet"))
    assert shard_files == sorted(rec.file for rec in read_records(run_dir / stage).values())


def temp_leftovers(run_dir: Path) -> list[Path]:
    """Temp files/folders of atomic writes anywhere in the run (the run lock and marker excepted)."""
    from labelfactory.store.run import MARKER

    return [p for p in run_dir.rglob(".*") if p.name not in (".lock", MARKER)]


def invoke(*args: str):
    """``labelfactory ARGS`` in this process (typer's CliRunner); returns the click Result.

    The status table is printed at 200 columns so its cells never wrap.
    """
    from rich.console import Console
    from typer.testing import CliRunner

    import labelfactory.cli as lf_cli

    saved = lf_cli.console
    lf_cli.console = Console(width=200)
    try:
        return CliRunner().invoke(lf_cli.app, list(args))
    finally:
        lf_cli.console = saved


def status_rows(output: str) -> dict[str, dict[str, str]]:
    """The ``labelfactory status`` table as {stage: {done, total, stale, failed, why stale}}."""
    rows = {}
    for line in output.splitlines():
        cells = [c.strip() for c in line.strip().strip("│┃|").replace("|", "│").split("│")]
        if len(cells) == 6 and cells[0] in STAGES:
            rows[cells[0]] = dict(zip(("done", "total", "stale", "failed", "why stale"), cells[1:]))
    return rows
