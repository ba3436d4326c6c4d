"""Batches built in DataLoader worker processes: the same training as in-process, whatever the count."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labelfactory.errors import DataError
from labelfactory.models import InputSpec, TeacherConfig, TrainConfig, build_model, make_local_queries, make_sample, train
from labelfactory.models.loader import step_batches
from labelfactory.models.schedule import FrameBatches
from tests.models.toy import toy_scene

TEACHER = TeacherConfig.tiny(lidar=True)
STEPS = TrainConfig(steps=5, lr=3e-3, warmup_steps=2, checkpoint_every=2, keep_checkpoints=3, seed=4)


def toy_sample(seed: int):
    """One toy frame's teacher sample (images and points from the toy scene)."""
    frame, boxes, names, images, points = toy_scene(seed, frame_id=f"f{seed}")
    local = make_local_queries(boxes + [0.3, 0, 0, 0, 0, 0, 0], names, boxes, names)
    return make_sample(frame, InputSpec.for_teacher(TEACHER), boxes, names, local=local, images=images, points=points)


def frame_batches() -> FrameBatches:
    return FrameBatches([0, 1, 2, 3], toy_sample, frames_per_batch=2, seed=4)


def state_digest(model) -> list[bytes]:
    state = model.state_dict()
    return [state[k].numpy().tobytes() for k in sorted(state)]


def test_workers_give_bit_identical_weights_and_losses():
    runs = {}
    for workers in (0, 2):
        model = build_model(TEACHER, 0)
        result = train(model, frame_batches(), STEPS, loader_workers=workers)
        runs[workers] = (state_digest(model), [h["loss"] for h in result.history])
    assert runs[2][0] == runs[0][0]
    assert runs[2][1] == runs[0][1]


def test_resume_with_workers_continues_like_an_uninterrupted_in_process_run(tmp_path):
    full = build_model(TEACHER, 0)
    full_run = train(full, frame_batches(), STEPS)
    first = train(build_model(TEACHER, 0), frame_batches(), STEPS, work_dir=tmp_path, stop_after=3, loader_workers=2)
    resumed = build_model(TEACHER, 9)
    second = train(resumed, frame_batches(), STEPS, work_dir=tmp_path, loader_workers=1)
    assert second.resumed_from == 3
    assert [h["loss"] for h in first.history + second.history] == [h["loss"] for h in full_run.history]
    assert state_digest(resumed) == state_digest(full)


def noisy(step: int) -> tuple[int, float, float, int]:
    """A 'batch' that draws from every global RNG a builder might use."""
    import random

    return step, float(np.random.random()), float(torch.rand(())), random.randrange(1 << 30)


@pytest.mark.parametrize("workers", [2])
def test_worker_rngs_depend_on_the_step_not_on_the_worker(workers):
    one = list(step_batches(noisy, 2, 9, workers=1, seed=7))
    other = list(step_batches(noisy, 2, 9, workers=workers, seed=7))
    assert [b[0] for b in one] == list(range(2, 9))  # in step order
    assert other == one
    assert len({b[1] for b in one}) == len(one)  # reseeded per step, not one stream restarted
    assert list(step_batches(noisy, 2, 9, workers=1, seed=8)) != one


def test_training_rng_is_untouched_by_the_loader():
    torch.manual_seed(3)
    before = torch.get_rng_state()
    list(step_batches(noisy, 0, 4, workers=2, seed=1))
    assert torch.equal(torch.get_rng_state(), before)


def test_a_daemonic_process_builds_in_process():
    """dask workers are daemonic (no children): the loader falls back to in-process batches."""
    from tests.models.daemon import in_a_daemon

    assert in_a_daemon(lambda: list(step_batches(int, 0, 4, workers=2))) == [0, 1, 2, 3]


def failing(step: int):
    if step == 2:
        raise DataError("image missing or unreadable", where="samples/CAM_FRONT/x.jpg", fix="check the dataset root")
    return step


def test_a_worker_error_is_raised_unchanged():
    with pytest.raises(DataError) as caught:
        list(step_batches(failing, 0, 5, workers=2))
    assert caught.value.where == "samples/CAM_FRONT/x.jpg" and caught.value.fix == "check the dataset root"
    with pytest.raises(ValueError, match="workers"):
        list(step_batches(failing, 0, 5, workers=-1))
