"""``teacher.ranks`` / ``student.ranks``: the fit stages train over several DDP processes; 1 keeps today's keys."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError

import labelfactory.stages.predict as predict_stage
import labelfactory.stages.student as student_stage
import labelfactory.stages.teacher as teacher_stage
from labelfactory.config import canonical_hash
from labelfactory.data.rows import frame_from_row
from labelfactory.models import load_model
from labelfactory.runtime.stage import FrameContext
from labelfactory.stages import all_stages
from labelfactory.store.shards import read_stage
from tests.learning.conftest import VAL_SCENE, fit_context
from tests.learning.test_teacher_stage import upstream  # noqa: F401  (the module fixture: ingest ... match)


@pytest.mark.parametrize("section", [teacher_stage.TeacherStageConfig, student_stage.StudentStageConfig])
def test_one_rank_keeps_the_cache_key_and_another_count_changes_it(section):
    default = canonical_hash(section().model_dump(mode="json"))
    assert "ranks" not in section().model_dump(mode="json")
    assert canonical_hash(section(ranks=1).model_dump(mode="json")) == default
    assert canonical_hash(section(ranks=2).model_dump(mode="json")) != default
    assert section(ranks=2).ranks_info() == {"ranks": 2} and section().ranks_info() == {}
    with pytest.raises(ValidationError):
        section(ranks=0)


@pytest.mark.parametrize("name", ["teacher", "student"])
def test_a_fit_stage_asks_dask_for_a_gpu_per_rank(name):
    stage = all_stages()[name]
    assert stage.resources_for(stage.config_type(device="cuda", ranks=2)) == {"GPU": 2}
    assert stage.resources_for(stage.config_type(device="cuda")) == {"GPU": 1}
    assert stage.resources_for(stage.config_type(device="cpu", ranks=2)) == {}


def test_the_student_trains_over_two_ranks_and_its_artifact_predicts(chain_run, tmp_path):
    cfg, run_dir = chain_run
    cfg = cfg.model_copy(deep=True)
    cfg.student.ranks = 2
    ctx = fit_context(cfg, run_dir, "student", tmp_path / "out", tmp_path / "work")
    student_stage.fit(ctx)
    info = json.loads((ctx.out_dir / "model.json").read_text())
    steps = -(-cfg.student.train.steps // 2)  # the same batches in half the steps
    assert info["ranks"] == 2 and info["steps"] == steps and info["history"]["steps"] == steps
    assert (ctx.work_dir / f"ckpt-{steps:08d}.pt").exists()  # rank 0's checkpoint
    load_model(ctx.out_dir / "model.pt")
    cfg.predict.score_threshold = 0.0
    artifacts = {"student": ctx.out_dir}
    state = predict_stage.setup(cfg.predict, cfg, artifacts)
    row = next(r for r in read_stage(run_dir / "ingest").to_pylist() if r["scene_id"] == VAL_SCENE)
    frame = frame_from_row(row)
    out = predict_stage.run_frame(FrameContext(frame.frame_id, frame, cfg.predict, cfg, {}, artifacts, state))
    assert out.num_rows > 0 and np.isfinite(out["x"].to_numpy()).all()


def test_the_teacher_trains_over_two_ranks_with_loader_workers_of_their_own(learning_config, upstream, tmp_path):
    cfg = learning_config("teacher.ranks=2", "teacher.loader_workers=1", run_dir=upstream, teacher_steps=4)
    ctx = fit_context(cfg, upstream, "teacher", tmp_path / "out", tmp_path / "work")
    teacher_stage.fit(ctx)
    info = json.loads((ctx.out_dir / "model.json").read_text())
    assert info["ranks"] == 2 and info["steps"] == 2 and info["history"]["steps"] == 2
    assert (ctx.work_dir / "ckpt-00000002.pt").exists()
    assert load_model(ctx.out_dir / "model.pt").kind == "teacher"


class _Cluster:
    """A concurrent executor whose workers advertise no resources."""

    concurrent = True

    def can_place(self, resources: dict) -> bool:
        return False

    def close(self) -> None:
        pass


@pytest.mark.parametrize("resources, warned", [({"GPU": 2}, True), ({"GPU": 1}, False), ({}, False)])
def test_a_multi_rank_fit_no_worker_can_take_trains_here_and_says_so(resources, warned, tmp_path, monkeypatch):
    import io
    from types import SimpleNamespace

    from rich.console import Console

    import labelfactory.runtime.fit as fit
    from labelfactory.config import load_config
    from labelfactory.runtime.runner import Runner

    trained = []
    monkeypatch.setattr(fit, "execute_fit", lambda *args: trained.append(args))
    out = io.StringIO()
    runner = Runner(load_config(None, [f'run.dir="{tmp_path / "run"}"']), executor=_Cluster(),
                    console=Console(file=out, width=400))
    stage = SimpleNamespace(name="teacher", resources_of=lambda section: resources)
    runner._run_fit(stage, SimpleNamespace(key=None))
    assert len(trained) == 1  # in this process
    text = out.getvalue()
    assert ("warning: teacher: no dask worker advertises GPU=2" in text) == warned
    if warned:
        assert "teacher.ranks" in text and "DASK_DISTRIBUTED__WORKER__DAEMON=False" in text
