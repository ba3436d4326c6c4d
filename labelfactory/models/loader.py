"""Training batches built in worker processes, ahead of the step that uses them.

:func:`step_batches` yields ``batches(step)`` for every step of a run, in step order. With
``workers = 0`` they are built here, when asked (the in-process path). With ``workers > 0`` a
``torch.utils.data.DataLoader`` builds them in that many worker processes (``prefetch`` batches
each in flight) while the step runs: image decoding, resizing and point loading (numpy, on the
host) overlap the forward and backward pass. The loader makes one pass over all the steps of the
run, so its workers start once and live for the whole training (what ``persistent_workers`` buys
a loader iterated once per epoch).

Results do not depend on the worker count: the batch of a step is a function of the step alone
(:class:`~labelfactory.models.schedule.FrameBatches`), every worker's RNGs (``random``, numpy,
torch) are reseeded from ``(seed, step)`` before each batch is built, and the loader's own base
seed comes from a generator seeded by ``seed``, so the training process's torch RNG is not
touched. A :class:`~labelfactory.errors.LabelFactoryError` raised while a worker builds a batch is
raised here unchanged (same type, ``where`` and ``fix``), as on the in-process path. ``batches``
and what it holds must be picklable when the start method is not ``fork``. A daemonic process
(a dask worker under its nanny, where a fit stage that asks for a GPU trains) cannot start
worker processes: there the batches are built in-process, with a warning that names the dask
setting that allows them (``distributed.worker.daemon: false``).
"""

from __future__ import annotations

import logging
import multiprocessing
import random
from dataclasses import dataclass
from typing import Callable, Iterator, TypeVar

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from labelfactory.errors import LabelFactoryError

T = TypeVar("T")
log = logging.getLogger(__name__)


@dataclass
class _Failed:
    """A worker's batch-building error, carried to the training process to be raised there."""

    error: LabelFactoryError


def step_seed(seed: int, step: int) -> int:
    """The RNG seed a worker uses for the batch of ``step`` (31 bits, numpy accepts it)."""
    return (int(seed) * 1_000_003 + int(step)) % (2**31 - 1)


class _Steps(Dataset):
    """``step -> batches(step)`` over the steps ``[start, end)``, RNGs reseeded per step."""

    def __init__(self, batches: Callable[[int], T], start: int, end: int, seed: int):
        self.batches, self.start, self.end, self.seed = batches, start, end, seed

    def __len__(self) -> int:
        return self.end - self.start

    def __getitem__(self, index: int):
        step = self.start + index
        s = step_seed(self.seed, step)
        random.seed(s)
        np.random.seed(s)
        torch.manual_seed(s)
        try:
            return self.batches(step)
        except LabelFactoryError as exc:
            return _Failed(exc)


def _as_built(item):
    """The loader's collate: a built batch passes unchanged (no auto-collation, no conversion)."""
    return item


def step_batches(batches: Callable[[int], T], start: int, end: int, *, workers: int = 0, seed: int = 0,
                 prefetch: int = 2, pin_memory: bool = False) -> Iterator[T]:
    """``batches(step)`` for ``step`` in ``[start, end)``, in order: built here (``workers = 0``) or in
    ``workers`` processes, ``prefetch`` batches ahead each (module doc). ``pin_memory``: page-locked
    host tensors, for copies to a CUDA device."""
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if workers and multiprocessing.current_process().daemon:
        log.warning(f"{multiprocessing.current_process().name} is a daemonic process and cannot start {workers} batch "
                    "loader worker(s): building the batches in-process (the same results, slower); start dask workers "
                    "with DASK_DISTRIBUTED__WORKER__DAEMON=False to allow them")
        workers = 0
    if workers == 0 or end <= start:
        yield from (batches(step) for step in range(start, end))
        return
    loader = DataLoader(_Steps(batches, start, end, seed), batch_size=None, shuffle=False, num_workers=workers,
                        collate_fn=_as_built, prefetch_factor=prefetch, pin_memory=pin_memory,
                        generator=torch.Generator().manual_seed(int(seed)))
    for item in loader:
        if isinstance(item, _Failed):
            raise item.error
        yield item
