"""Fixtures of the learning-stage tests: tiny models, a tiny run of the whole chain, fit contexts.

The learning stages run on the session's tiny synthetic dataset (12 frames, 3 scenes) with the
``tiny()`` model configurations and a few training steps, so the whole chain takes seconds.
``holdout`` keeps ``scene-0002`` for validation.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable

import pyarrow.compute as pc
import pytest

from labelfactory.data.frame import Frame
from labelfactory.data.rows import frame_from_row
from labelfactory.models import StudentConfig, TeacherConfig
from labelfactory.runtime.runner import Runner
from labelfactory.runtime.stage import FitContext
from labelfactory.stages import all_stages
from labelfactory.store.shards import read_stage

VAL_SCENE = "scene-0002"


def toml_value(value) -> str:
    """A Python value as a TOML inline value (for ``section.key=value`` overrides)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items() if v is not None) + "}"
    raise TypeError(f"no TOML form for {value!r}")


def tiny_overrides(teacher_steps: int = 8, student_steps: int = 8) -> list[str]:
    """Overrides that make every learning stage train tiny models for a few steps."""
    teacher = TeacherConfig.tiny(lidar=True).model_dump(mode="json")
    student = StudentConfig.tiny().model_dump(mode="json")
    return [
        f"teacher.model={toml_value(teacher)}", "teacher.epochs=0",
        f"teacher.train={{steps = {teacher_steps}, warmup_steps = 2, checkpoint_every = 3, log_every = 4}}",
        f"student.model={toml_value(student)}", "student.epochs=0",
        f"student.train={{steps = {student_steps}, warmup_steps = 2, checkpoint_every = 3, log_every = 4}}",
        "teacher_heatmaps.k=16", "holdout.val_fraction=0.34", "holdout.seed=0",
    ]


def run_through(cfg, last: str) -> None:
    """Run every registered stage up to and including ``last``, in registry order."""
    names = list(all_stages())
    runner = Runner(cfg)
    try:
        runner.run(only=names[: names.index(last) + 1])
    finally:
        runner.close()


def link_run(src: Path, dst: Path, stages: list[str]) -> None:
    """A new run at ``dst`` sharing some stages of the run at ``src`` (hard links, no copies)."""
    from labelfactory.store.run import RunStore

    for name in stages:
        RunStore(dst).share_stage(RunStore(src), name)


def fit_context(cfg, run_dir: Path, stage: str, out_dir: Path, work_dir: Path,
                transform: Callable[[Frame], Frame] = lambda f: f) -> FitContext:
    """A FitContext over a finished run, with every frame passed through ``transform``."""
    frames = [transform(frame_from_row(r)) for r in read_stage(run_dir / "ingest").to_pylist()]

    def read(name: str):
        tbl = read_stage(run_dir / name)
        for fr in frames:
            yield fr, tbl.filter(pc.equal(tbl["frame_id"], fr.frame_id))

    out_dir.mkdir(parents=True, exist_ok=True)
    work_dir.mkdir(parents=True, exist_ok=True)
    ups = all_stages()[stage].inputs
    artifacts = {n: run_dir / n / "artifact" for n in ups if all_stages()[n].kind == "fit"}
    return FitContext(section=getattr(cfg, stage), run_config=cfg, out_dir=out_dir, work_dir=work_dir, artifacts=artifacts,
                      read=read, frames=lambda: iter(frames))


@pytest.fixture
def learning_config(make_config):
    """``make_config`` plus the tiny learning overrides."""

    def make(*overrides: str, run_dir: Path | None = None, teacher_steps: int = 8, student_steps: int = 8):
        return make_config(*tiny_overrides(teacher_steps, student_steps), *overrides, run_dir=run_dir)

    return make


@pytest.fixture(scope="session")
def chain_run(tiny_dataset, tmp_path_factory) -> tuple[object, Path]:
    """The whole chain (ingest ... predict) run once on the tiny dataset: (config, run dir)."""
    from labelfactory.config import load_config

    run_dir = tmp_path_factory.mktemp("chain") / "run"
    cfg = load_config(None, [f'run.dir="{run_dir}"', "run.shard_size=4", 'dataset.kind="nuscenes"',
                             f'dataset.root="{tiny_dataset}"', 'dataset.version="v1.0-synthetic"', *tiny_overrides()])
    runner = Runner(cfg)
    try:
        runner.run()
    finally:
        runner.close()
    return cfg, run_dir
