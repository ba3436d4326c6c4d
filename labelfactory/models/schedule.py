"""The training data order and length of a fit stage.

* :class:`FrameBatches`: ``step -> Batch`` over training items, built on the fly (images and
  points are decoded per step, never all held in memory), in a permutation seeded per epoch so
  that a resumed training sees exactly the batches an uninterrupted one would.
* :func:`training_schedule`: the step count (from epochs) and the capped warm-up.
"""

from __future__ import annotations

from typing import Callable, Generic, Sequence, TypeVar

import numpy as np
import torch

from labelfactory.models.batch import Batch, FrameSample, collate
from labelfactory.models.config import TrainConfig

T = TypeVar("T")


class FrameBatches(Generic[T]):
    """``step -> Batch``: ``frames_per_batch`` items per step, built by ``build(item)`` on demand.

    Every epoch visits ``len(items) // frames_per_batch`` batches (at least one) in a permutation
    seeded by ``(seed, epoch)``, so the batch of a step depends on the step alone.
    """

    def __init__(self, items: Sequence[T], build: Callable[[T], FrameSample], frames_per_batch: int, seed: int):
        if not items:
            raise ValueError("FrameBatches needs at least one item")
        self.items = list(items)
        self.build = build
        self.per_batch = max(1, min(int(frames_per_batch), len(self.items)))
        self.seed = int(seed)
        self.batches_per_epoch = len(self.items) // self.per_batch

    def indices(self, step: int) -> list[int]:
        """Item indices of the batch of ``step``."""
        epoch, pos = divmod(int(step), self.batches_per_epoch)
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        perm = torch.randperm(len(self.items), generator=gen).tolist()
        return perm[pos * self.per_batch : (pos + 1) * self.per_batch]

    def __call__(self, step: int) -> Batch:
        return collate([self.build(self.items[i]) for i in self.indices(step)])


def training_schedule(train: TrainConfig, epochs: float, batches_per_epoch: int) -> TrainConfig:
    """The loop config of a fit stage: ``ceil(epochs x batches_per_epoch)`` steps, at most
    ``train.steps`` (``epochs = 0``: exactly ``train.steps``); the warm-up is capped at a fifth of
    the steps so that short trainings on small datasets still reach the full learning rate."""
    steps = train.steps if epochs <= 0 else max(1, min(train.steps, int(np.ceil(epochs * batches_per_epoch))))
    return train.model_copy(update={"steps": steps, "warmup_steps": min(train.warmup_steps, max(1, steps // 5))})
