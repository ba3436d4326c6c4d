"""The intra-op thread count: set for a block and restored, recorded in checkpoints, checked on resume,
and out of the cache key at its default."""

from __future__ import annotations

import logging

import pytest
import torch

from labelfactory.config import config_to_dict, stage_config_hash
from labelfactory.errors import StageError
from labelfactory.models import StudentConfig, TrainConfig, build_model, train
from labelfactory.models.checkpoint import list_checkpoints
from labelfactory.models.threads import check_resume, provenance, torch_threads
from tests.models.test_train import student_batches

STEPS = TrainConfig(steps=4, lr=3e-3, warmup_steps=1, checkpoint_every=2)


def test_torch_threads_sets_the_count_for_the_block_and_restores_it():
    before = torch.get_num_threads()
    with torch_threads(before + 1):
        assert torch.get_num_threads() == before + 1
        assert provenance() == {"threads": before + 1, "torch": torch.__version__}
    assert torch.get_num_threads() == before
    with pytest.raises(ValueError, match="threads must be >= 1"):
        with torch_threads(0):
            pass


def test_checkpoints_record_the_count_and_another_count_is_not_resumed(tmp_path):
    with torch_threads(2):
        train(build_model(StudentConfig.tiny(), 0), student_batches(), STEPS, work_dir=tmp_path, stop_after=2)
    ckpt = torch.load(list_checkpoints(tmp_path)[0][1], weights_only=True)
    assert ckpt["threads"] == 2 and ckpt["torch"] == torch.__version__
    with torch_threads(1), pytest.raises(StageError, match="trained under 2 intra-op thread") as err:
        train(build_model(StudentConfig.tiny(), 0), student_batches(), STEPS, work_dir=tmp_path)
    assert "threads = 2" in err.value.fix and "ckpt-00000002.pt" in str(err.value.where)
    with torch_threads(2):  # the same count resumes
        assert train(build_model(StudentConfig.tiny(), 0), student_batches(), STEPS, work_dir=tmp_path).resumed_from == 2


def test_a_checkpoint_without_a_record_or_of_another_torch_resumes_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="labelfactory.models.threads"):
        check_resume({}, "ckpt-a")
        check_resume({"threads": torch.get_num_threads(), "torch": "0.0.1"}, "ckpt-b")
    assert "ckpt-a: the checkpoint records no thread count" in caplog.text
    assert "ckpt-b: the checkpoint was written by torch 0.0.1" in caplog.text


def test_threads_enters_the_cache_key_only_when_set(make_config):
    default, explicit, two = make_config(), make_config("teacher.threads=1"), make_config("teacher.threads=2")
    assert "threads" not in config_to_dict(default)["teacher"]
    assert config_to_dict(two)["teacher"]["threads"] == 2
    uses = ("classes", "holdout")
    assert stage_config_hash(default, "teacher", uses) == stage_config_hash(explicit, "teacher", uses)
    assert stage_config_hash(default, "teacher", uses) != stage_config_hash(two, "teacher", uses)
    for name in ("student", "refine", "teacher_heatmaps", "predict"):
        assert getattr(default, name).threads == 1
