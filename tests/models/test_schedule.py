"""labelfactory.models.schedule: seeded frame batches and the step schedule of a fit stage."""

from __future__ import annotations

import pytest

from labelfactory.models import FrameSample, TrainConfig
from labelfactory.models.schedule import FrameBatches, training_schedule


def test_frame_batches_depend_on_the_step_alone_and_cover_each_epoch():
    built = []

    def build(item):
        built.append(item)
        return FrameSample(str(item))

    batches = FrameBatches(list(range(7)), build, frames_per_batch=2, seed=3)
    assert batches.batches_per_epoch == 3
    epoch0 = [i for s in range(3) for i in batches.indices(s)]
    assert len(set(epoch0)) == 6  # one permutation per epoch, the remainder left out
    assert [batches.indices(s) for s in range(9)] == [FrameBatches(list(range(7)), build, 2, 3).indices(s) for s in range(9)]
    assert batches.indices(3) != batches.indices(0) or batches.indices(4) != batches.indices(1)
    assert batches(5).frame_ids == [str(i) for i in batches.indices(5)]
    assert FrameBatches([1], build, 4, 0).batches_per_epoch == 1
    with pytest.raises(ValueError):
        FrameBatches([], build, 2, 0)


def test_training_schedule_counts_epochs_and_caps_steps():
    train = TrainConfig(steps=800, warmup_steps=50)
    assert training_schedule(train, 5.0, 120).steps == 600
    assert training_schedule(train, 10.0, 120).steps == 800
    short = training_schedule(train, 2.0, 6)
    assert short.steps == 12 and short.warmup_steps == 2
    assert training_schedule(train, 0.0, 6).steps == 800
