"""Data-parallel training (``ranks = 2`` on gloo): what the ranks train on, that they agree, resume and fail loudly."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
import torch

from labelfactory.errors import ConfigError, DataError, StageError
from labelfactory.models import TrainConfig, build_model, collate, train
from labelfactory.models.distributed import check_ranks, params_digest, rank_schedule
from labelfactory.models.schedule import FrameBatches
from tests.models.daemon import in_a_daemon
from tests.models.test_student import CFG, sample

STEPS = TrainConfig(steps=4, lr=3e-3, warmup_steps=1, checkpoint_every=2, keep_checkpoints=3, seed=4)


def batches() -> FrameBatches:
    """Six toy frames, one per batch: rank r of 2 trains on batches 2k + r of this order."""
    return FrameBatches(list(range(6)), sample, frames_per_batch=1, seed=4)


class _Pair:
    """Two batches that move to a device together (the reference run's 'batch')."""

    def __init__(self, first, second):
        self.first, self.second = first, second

    def to(self, device):
        return _Pair(self.first.to(device), self.second.to(device))


class _MeanOfTwo(torch.nn.Module):
    """The student trained on the mean loss of two batches: the gradient that DDP's averaged one equals."""

    kind = "student"

    def __init__(self, model):
        super().__init__()
        self.model = model

    def training_loss(self, pair: _Pair, step: int):
        (a, parts_a), (b, parts_b) = (self.model.training_loss(x, step) for x in (pair.first, pair.second))
        return (a + b) / 2, {k: (parts_a[k] + parts_b[k]) / 2 for k in parts_a}

    def grad_clip_groups(self):
        return self.model.grad_clip_groups() if hasattr(self.model, "grad_clip_groups") else [list(self.parameters())]


@pytest.fixture(scope="module")
def two_ranks():
    """(model, result) of an uninterrupted 2-rank training of STEPS."""
    model = build_model(CFG, 0)
    return model, train(model, batches(), STEPS, ranks=2)


def test_two_ranks_train_the_interleaved_batches_on_averaged_gradients(two_ranks):
    model, result = two_ranks
    assert result.steps == STEPS.steps and len(result.history) == STEPS.steps
    assert len(result.rank_digests) == 2 and len(set(result.rank_digests)) == 1  # every rank took the same steps
    assert result.rank_digests[0] == params_digest(model)  # the caller holds rank 0's weights
    source = batches()
    reference = _MeanOfTwo(build_model(CFG, 0))
    ref = train(reference, lambda step: _Pair(source(2 * step), source(2 * step + 1)), STEPS)
    np.testing.assert_allclose([h["loss"] for h in result.history], [h["loss"] for h in ref.history], rtol=1e-4)
    ours, theirs = model.state_dict(), reference.model.state_dict()
    for key, value in ours.items():
        if value.is_floating_point() and "running" not in key:  # BatchNorm statistics are rank 0's alone
            torch.testing.assert_close(value, theirs[key], rtol=1e-4, atol=1e-5, msg=key)
    one = build_model(CFG, 0)
    train(one, source, STEPS)
    assert params_digest(one) != params_digest(model)  # 2 ranks are not one process on half the batches
    losses = [h["loss"] for h in result.history]
    assert losses[-1] < losses[0]


def test_two_ranks_resume_from_rank_0s_checkpoint_like_an_uninterrupted_run(two_ranks, tmp_path):
    model, full = two_ranks
    first = train(build_model(CFG, 0), batches(), STEPS, ranks=2, work_dir=tmp_path, stop_after=2)
    assert first.steps == 2 and sorted(p.name for p in tmp_path.glob("ckpt-*.pt")) == ["ckpt-00000002.pt"]
    resumed = build_model(CFG, 7)
    second = train(resumed, batches(), STEPS, ranks=2, work_dir=tmp_path)
    assert second.resumed_from == 2
    assert [h["loss"] for h in first.history + second.history] == [h["loss"] for h in full.history]
    assert params_digest(resumed) == params_digest(model)


class _Failing:
    """``sample`` for every batch but ``bad``, where the rank building it dies by ``how``."""

    def __init__(self, bad: int, how: str):
        self.bad, self.how = bad, how

    def __call__(self, step: int):
        if step == self.bad:
            if self.how == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            if self.how == "bug":
                raise ValueError("a bug in the batch builder")
            raise DataError("the frame cannot be read", where="frame f3", fix="check the file")
        return collate([sample(step % 4)])


@pytest.mark.parametrize("how,message", [("kill", r"rank 1 of 2: the rank died \(signal SIGKILL\)"),
                                         ("bug", r"rank 1 of 2: the rank failed: ValueError: a bug in the batch builder")])
def test_a_rank_that_dies_or_fails_is_a_stage_error_naming_it(how, message):
    with pytest.raises(StageError, match=message):
        train(build_model(CFG, 0), _Failing(3, how), STEPS, ranks=2)  # batch 3 = step 1 of rank 1


def test_a_ranks_own_error_is_raised_unchanged():
    with pytest.raises(DataError, match="frame f3: the frame cannot be read") as caught:
        train(build_model(CFG, 0), _Failing(2, "raise"), STEPS, ranks=2)  # batch 2 = step 1 of rank 0
    assert caught.value.fix == "check the file"


def test_unpicklable_batches_are_refused_before_any_rank_starts():
    source = batches()
    with pytest.raises(StageError, match="cannot be sent to its ranks"):
        train(build_model(CFG, 0), lambda step: source(step), STEPS, ranks=2)


def test_a_daemonic_process_cannot_start_ranks_and_says_how_to_allow_them():
    message = in_a_daemon(lambda: train(build_model(CFG, 0), batches(), STEPS, ranks=2))
    assert message.startswith("StageError(") and "daemonic" in message
    assert "DASK_DISTRIBUTED__WORKER__DAEMON=False" in message


def test_check_ranks_allows_one_rank_per_visible_gpu():
    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    assert check_ranks(2, cuda, "student.ranks", gpus=2) == 2
    assert check_ranks(8, cpu, "student.ranks", gpus=0) == 8
    assert check_ranks(1, torch.device("cuda", 3), "student.ranks", gpus=4) == 1
    with pytest.raises(ConfigError, match=r"student.ranks: 3 ranks asked for on CUDA, but 2 GPU\(s\) are visible"):
        check_ranks(3, cuda, "student.ranks", gpus=2)
    with pytest.raises(ConfigError, match="names one GPU"):
        check_ranks(2, torch.device("cuda", 1), "student.ranks", gpus=4)
    with pytest.raises(ConfigError, match=">= 1"):
        check_ranks(0, cpu)


def test_rank_schedule_keeps_the_epochs_in_fewer_steps():
    cfg = TrainConfig(steps=801, warmup_steps=50)
    assert rank_schedule(cfg, 1) is cfg
    two = rank_schedule(cfg, 2)
    assert (two.steps, two.warmup_steps, two.lr) == (401, 25, cfg.lr)
