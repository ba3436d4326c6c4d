"""The intra-op thread count of a torch stage, fixed by its config so results do not depend on the host.

torch's CPU kernels (convolutions, matrix products, reductions) split their float sums by the
intra-op thread count, so the same forward pass gives different last bits under another count, and
a few hundred training steps turn those bits into another model (synthetic novel4: fused unseen AP
0.368 under one thread, 0.392 under another count). The split is static, so the machine's load
does not matter; the count does. So every torch stage runs its block under :func:`torch_threads` with its
section's ``threads`` (:class:`~labelfactory.models.device.TorchSection`, default 1: the count the
pinned tests and the stage-version guard use), whatever ``OMP_NUM_THREADS`` or the core count says.

* :func:`torch_threads` / :func:`section_threads`: the count for a block / a stage function;
* :func:`provenance`: ``{"threads", "torch"}`` of the running process, recorded in training
  checkpoints and in an artifact's ``model.json``;
* :func:`check_resume`: a checkpoint written under another count cannot continue the same
  training (an error); another torch version, or a checkpoint without a record, a warning.
"""

from __future__ import annotations

import functools
import logging
from contextlib import contextmanager
from typing import Any, Callable, Iterator, TypeVar

import torch

from labelfactory.errors import StageError

log = logging.getLogger(__name__)
F = TypeVar("F", bound=Callable[..., Any])


@contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """Run the block with ``threads`` intra-op threads (``torch.set_num_threads``), restoring the
    previous count after it."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def section_threads(fn: F) -> F:
    """A stage function (``fit(ctx)`` / ``run_frame(ctx)``) run under ``ctx.section.threads``."""

    @functools.wraps(fn)
    def wrapper(ctx, *args, **kwargs):
        with torch_threads(ctx.section.threads):
            return fn(ctx, *args, **kwargs)

    return wrapper  # type: ignore[return-value]


def provenance() -> dict[str, Any]:
    """What a result of this process depends on beyond config and seed: the intra-op thread count
    now in force and the torch version."""
    return {"threads": torch.get_num_threads(), "torch": str(torch.__version__)}


def check_resume(checkpoint: dict, where: str) -> None:
    """Refuse to continue a training checkpoint written under another thread count (the resumed run
    would not equal an uninterrupted one); warn when it has no record or another torch version."""
    now = provenance()
    threads = checkpoint.get("threads")
    if threads is None:
        log.warning(f"{where}: the checkpoint records no thread count; the resumed training may differ from an "
                    f"uninterrupted one under {now['threads']} thread(s)")
    elif threads != now["threads"]:
        raise StageError(f"the checkpoint was trained under {threads} intra-op thread(s), this run uses {now['threads']}",
                         where=where, fix=f"set the stage's threads = {threads} to resume it, or delete the stage's "
                                          "_work folder to train from the start")
    if checkpoint.get("torch", now["torch"]) != now["torch"]:
        log.warning(f"{where}: the checkpoint was written by torch {checkpoint['torch']}, this is torch {now['torch']}: "
                    "the resumed training may differ from an uninterrupted one")
