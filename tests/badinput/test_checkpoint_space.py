"""A full disk while a fit stage saves a resume checkpoint (issue #16 item 9): an error naming the
file, the free space and the step a rerun resumes from, never torch's bare ``unexpected pos``; no
temp file is left in the work directory, and the rerun resumes from the last good checkpoint."""

from __future__ import annotations

import errno

import pytest
import torch

import labelfactory.models.checkpoint as checkpoint
from labelfactory.errors import StageError
from labelfactory.models import StudentConfig, TrainConfig, build_model, train
from tests.models.test_train import student_batches

STUDENT = StudentConfig.tiny()
STEPS = TrainConfig(steps=6, lr=3e-3, warmup_steps=2, checkpoint_every=2, keep_checkpoints=3, seed=4)
TORCH_WRITE = "[enforce fail at inline_container.cc:603] . unexpected pos 1088 vs 982"


def _failing_save(monkeypatch, error: BaseException, after: int = 1) -> None:
    """torch.save writes ``after`` files, then half a file and raises ``error`` (as on a full disk)."""
    real = torch.save
    calls = {"n": 0}

    def save(obj, path, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > after:
            with open(path, "wb") as fh:
                fh.write(b"PK\x03\x04 half a checkpoint")
            raise error
        return real(obj, path, *args, **kwargs)

    monkeypatch.setattr(checkpoint.torch, "save", save)


def _files(work_dir) -> list[str]:
    return sorted(p.name for p in work_dir.iterdir())


def _train_into(work_dir):
    return train(build_model(STUDENT, 0), student_batches(), STEPS, work_dir=work_dir)


@pytest.mark.parametrize("error", [OSError(errno.ENOSPC, "No space left on device"), OSError(errno.EDQUOT, "Disk quota exceeded")],
                         ids=["ENOSPC", "EDQUOT"])
def test_a_full_disk_at_a_checkpoint_names_the_file_and_the_step_to_resume_from(error, tmp_path, monkeypatch):
    _failing_save(monkeypatch, error)
    with pytest.raises(StageError) as info:
        _train_into(tmp_path)
    text = str(info.value)
    assert "no space left on the device writing" in text and "ckpt-00000004.pt" in text and "MB free" in text
    assert "rerun the same command to resume from step 2" in text
    assert _files(tmp_path) == ["ckpt-00000002.pt"], "no temp file and no half checkpoint is left"
    monkeypatch.undo()  # space freed: the rerun resumes from the last good checkpoint
    assert _train_into(tmp_path).resumed_from == 2


def test_torchs_unexpected_pos_with_little_free_space_is_a_full_disk(tmp_path, monkeypatch):
    _failing_save(monkeypatch, RuntimeError(TORCH_WRITE), after=0)
    monkeypatch.setattr(checkpoint, "free_bytes", lambda path: 4096)
    with pytest.raises(StageError) as info:
        _train_into(tmp_path)
    text = str(info.value)
    assert "no space left on the device writing" in text and "(0 MB free" in text and "unexpected pos" not in text
    assert "start training again (no checkpoint was written yet)" in text
    assert _files(tmp_path) == []


def test_torchs_write_failure_with_space_left_says_what_torch_said(tmp_path, monkeypatch):
    _failing_save(monkeypatch, RuntimeError(TORCH_WRITE))
    with pytest.raises(StageError) as info:
        _train_into(tmp_path)
    text = str(info.value)
    assert "ckpt-00000004.pt failed (torch: " in text and "unexpected pos" in text and "MB free" in text
    assert "resume from step 2" in text
    assert _files(tmp_path) == ["ckpt-00000002.pt"]


def test_another_error_while_saving_is_not_called_a_full_disk(tmp_path, monkeypatch):
    _failing_save(monkeypatch, RuntimeError("cannot pickle this"))
    with pytest.raises(RuntimeError, match="cannot pickle this"):
        _train_into(tmp_path)
    assert _files(tmp_path) == ["ckpt-00000002.pt"]


def test_a_full_disk_writing_the_model_file_is_a_clear_error(tmp_path, monkeypatch):
    _failing_save(monkeypatch, OSError(errno.ENOSPC, "No space left on device"), after=0)
    with pytest.raises(StageError, match="no space left on the device writing .*model.pt"):
        checkpoint.save_model(build_model(STUDENT, 0), tmp_path / "model.pt")
    assert _files(tmp_path) == []


def test_labelfactory_run_prints_the_error_line_and_leaves_no_temp_in_the_work_dir(small_dataset, tmp_path, monkeypatch):
    from tests.distributed.pipeline import invoke, set_args

    run_dir = tmp_path / "run"
    args = set_args(run_dir, small_dataset, shard_size=2)
    assert invoke("run", *args, "--until", "match").exit_code == 0
    _failing_save(monkeypatch, RuntimeError(TORCH_WRITE), after=0)
    monkeypatch.setattr(checkpoint, "free_bytes", lambda path: 0)
    result = invoke("run", *args, "--until", "teacher")
    assert result.exit_code == 1, result.output
    assert "error:" in result.output and "no space left on the device writing" in result.output, result.output
    assert "fix: free space and rerun the same command" in result.output and "Traceback" not in result.output
    left = sorted(p.name for p in (run_dir / "teacher" / "_work").rglob("*") if p.is_file())
    assert left == ["history.jsonl"], "the loss log only: no checkpoint, no temp file"
