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
from labelfactory.models import load_model
from labelfactory.runtime.stage import FrameContext
from labelfactory.data.rows import frame_from_row
from labelfactory.store.shards import read_stage
from tests.learning.conftest import VAL_SCENE, fit_context


@pytest.mark.parametrize("section", [teacher_stage.TeacherStageConfig, student_stage.StudentStageConfig])
def test_one_rank_keeps_the_cache_key_and_another_count_changes_it(section):
    default = canonical_hash(section().model_dump(mode="json"))
    assert "ranks" not in section().model_dump(mode="json")
    assert canonical_hash(section(ranks=1).model_dump(mode="json")) == default
    assert canonical_hash(section(ranks=2).model_dump(mode="json")) != default
    assert section(ranks=2).ranks_info() == {"ranks": 2} and section().ranks_info() == {}
    with pytest.raises(ValidationError):
        section(ranks=0)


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
