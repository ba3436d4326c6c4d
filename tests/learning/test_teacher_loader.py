"""teacher stage: ``teacher.loader_workers`` builds the batches in worker processes and trains the same model."""

from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError

import labelfactory.stages.teacher as teacher_stage
from labelfactory.config import canonical_hash
from labelfactory.models import load_model
from tests.learning.conftest import fit_context
from tests.learning.test_teacher_stage import upstream  # noqa: F401  (the module fixture: ingest ... match)


def test_loader_workers_train_the_same_teacher(learning_config, upstream, tmp_path):
    states = {}
    for workers in (0, 2):
        cfg = learning_config(f"teacher.loader_workers={workers}", run_dir=upstream, teacher_steps=4)
        ctx = fit_context(cfg, upstream, "teacher", tmp_path / f"w{workers}" / "out", tmp_path / f"w{workers}" / "work")
        teacher_stage.fit(ctx)
        states[workers] = load_model(ctx.out_dir / "model.pt").state_dict()
    assert states[0].keys() == states[2].keys()
    assert all(torch.equal(states[0][k], states[2][k]) for k in states[0])


def test_loader_workers_at_0_keep_the_cache_key():
    cfg = teacher_stage.TeacherStageConfig
    assert "loader_workers" not in cfg().model_dump(mode="json")
    assert canonical_hash(cfg(loader_workers=0).model_dump(mode="json")) == canonical_hash(cfg().model_dump(mode="json"))
    with pytest.raises(ValidationError):
        cfg(loader_workers=-1)
