"""Data-parallel training of a fit stage over ``R`` processes of one machine (DDP).

With ``ranks = R > 1`` the training of :func:`~labelfactory.models.train.train` runs in ``R``
processes spawned here (``torch.multiprocessing``, start method ``spawn``), each holding a copy of
the model wrapped in :class:`torch.nn.parallel.DistributedDataParallel`:

* backend ``gloo`` on the CPU, ``nccl`` on CUDA with one process per visible GPU (rank ``r`` on
  ``cuda:r``; :func:`check_ranks` refuses more ranks than visible GPUs, or a ``cuda:N`` device);
* step ``k`` of rank ``r`` trains on batch ``k * R + r`` of the single-process batch order (the
  same seeded :class:`~labelfactory.models.schedule.FrameBatches`), and DDP averages the
  gradients over the ranks before every optimizer step, so every rank takes the same step;
* a fit stage keeps its epochs: :func:`rank_schedule` divides the steps (and the warm-up) by ``R``
  (a step trains on ``R`` batches); the learning rate is the configured one, not scaled;
* the logged losses are their mean over the ranks; the training RNG is reseeded before every step
  from ``(seed, k * R + r)``, so a resumed run continues exactly as an uninterrupted one;
* rank 0 alone writes checkpoints, progress lines and ``on_step`` records; every rank resumes
  from rank 0's last checkpoint. Results depend on ``R`` (the batches a step averages), not on
  the machine: rank 0's model comes back to the calling process (:func:`run_ranks`), which checks
  that every rank ended with the same weights (:attr:`TrainResult.rank_digests`).

Each rank runs under the caller's intra-op thread count (``threads`` each). A rank that raises a
:class:`~labelfactory.errors.LabelFactoryError` has it raised here unchanged; a rank that raises
anything else or dies (a signal, an exit) is a :class:`~labelfactory.errors.StageError` naming the
rank, and the other ranks are stopped (no hang). The model, the batches and ``on_step`` are
pickled to the ranks, so they must be picklable (module-level functions, not lambdas). A daemonic
process (a dask worker under its nanny) cannot start the ranks: an error names the dask setting
that allows them.
"""

from __future__ import annotations

import functools
import gc
import hashlib
import logging
import math
import multiprocessing
import pickle
import shutil
import tempfile
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Callable

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from labelfactory.errors import ConfigError, LabelFactoryError, StageError
from labelfactory.models.config import TrainConfig
from labelfactory.models.loader import step_seed

log = logging.getLogger(__name__)
#: How long a rank waits for the others at start-up and in a collective before it gives up.
TIMEOUT = timedelta(minutes=30)
_RESULT, _STORE = "result.pt", "store"


def check_ranks(ranks: int, device: torch.device, where: str = "ranks", gpus: int | None = None) -> int:
    """``ranks`` when ``device`` can hold that many training processes, else a :class:`ConfigError`
    naming ``where``: on CUDA at most the ``gpus`` visible GPUs (default: torch's count), and a
    device without an index (the ranks take ``cuda:0`` ... ``cuda:R-1``)."""
    if ranks < 1:
        raise ConfigError(f"ranks must be >= 1, got {ranks}", where=where, fix=f"set {where} = 1 (one process)")
    if ranks == 1 or device.type != "cuda":
        return ranks
    gpus = torch.cuda.device_count() if gpus is None else gpus
    if ranks > gpus:
        raise ConfigError(f"{ranks} ranks asked for on CUDA, but {gpus} GPU(s) are visible (one rank per GPU)",
                          where=where, fix=f"set {where} <= {gpus}, or make more GPUs visible (CUDA_VISIBLE_DEVICES)")
    if device.index is not None:
        raise ConfigError(f"device {str(device)!r} names one GPU, but {ranks} ranks use cuda:0 ... cuda:{ranks - 1}",
                          where=where, fix='set the device to "cuda" (or "auto") and choose the GPUs with '
                                           "CUDA_VISIBLE_DEVICES")
    return ranks


def rank_schedule(cfg: TrainConfig, ranks: int) -> TrainConfig:
    """The loop of ``cfg`` over ``ranks`` processes: ``ceil(steps / R)`` steps of ``R`` batches each
    (the same batches in all) and a warm-up of ``ceil(warmup_steps / R)``; ``cfg`` itself at 1."""
    if ranks == 1:
        return cfg
    return cfg.model_copy(update={"steps": math.ceil(cfg.steps / ranks),
                                  "warmup_steps": math.ceil(cfg.warmup_steps / ranks)})


def params_digest(model: torch.nn.Module) -> str:
    """sha256 of the bytes of every parameter (in name order): equal on ranks that took the same steps."""
    h = hashlib.sha256()
    for name, p in sorted(model.named_parameters()):
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _rank_batch(source: Callable[[int], Any], world: int, rank: int, step: int):
    """Rank ``rank``'s batch of step ``step``: batch ``step * world + rank`` of the one-process order."""
    return source(step * world + rank)


class _Loss(torch.nn.Module):
    """``model.training_loss`` as a module's forward, the call DDP synchronises gradients for."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch, step: int):
        return self.model.training_loss(batch, step)


@dataclass(frozen=True)
class RankGroup:
    """This process's place in a DDP training: ``rank`` of ``world``, training on ``device``."""

    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes checkpoints, progress and step records."""
        return self.rank == 0

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """``(batch, step) -> (loss, parts)`` of ``model`` under DDP (rank 0's weights broadcast first)."""
        ids = [self.device.index] if self.device.type == "cuda" else None
        return torch.nn.parallel.DistributedDataParallel(_Loss(model), device_ids=ids, find_unused_parameters=True)

    def shard(self, source: Callable[[int], Any]) -> Callable[[int], Any]:
        """``step -> batch`` of this rank (picklable when ``source`` is)."""
        return functools.partial(_rank_batch, source, self.world, self.rank)

    def loader_seed(self, seed: int) -> int:
        """The batch loader's seed of this rank (distinct per rank)."""
        return step_seed(seed, self.rank)

    def reseed(self, seed: int, step: int) -> None:
        """The training RNG of ``step`` on this rank: a function of the batch it trains on."""
        torch.manual_seed(step_seed(seed, step * self.world + self.rank))

    def mean_parts(self, loss: torch.Tensor, named: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """(the loss, the named parts), each averaged over the ranks (one all-reduce)."""
        values = torch.stack([loss.detach().double(), *(torch.as_tensor(v).detach().double().to(loss.device)
                                                        for v in named.values())])
        dist.all_reduce(values)
        values = (values / self.world).cpu()
        return values[0], {k: float(v) for k, v in zip(named, values[1:])}

    def digests(self, model: torch.nn.Module) -> list[str]:
        """:func:`params_digest` of every rank's model, in rank order."""
        out: list[str | None] = [None] * self.world
        dist.all_gather_object(out, params_digest(model))
        return [str(d) for d in out]


def rank_device(device: torch.device, rank: int) -> torch.device:
    """The device of ``rank``: ``cuda:rank`` on CUDA, else ``device``."""
    return torch.device("cuda", rank) if device.type == "cuda" else device


@dataclass
class _Job:
    """What every rank runs: ``loop(model, batches, cfg, group=..., **kwargs)``."""

    loop: Callable
    model: torch.nn.Module
    batches: Any
    cfg: TrainConfig
    kwargs: dict[str, Any]
    device: torch.device
    world: int
    threads: int


def _error_path(scratch: Path, rank: int) -> Path:
    return scratch / f"error-{rank}.pkl"


def _rank_main(rank: int, blob: bytes, scratch: str) -> None:
    """One rank: join the group, train, and (rank 0) leave the model and the result in ``scratch``."""
    scratch_dir = Path(scratch)
    job: _Job = pickle.loads(blob)
    torch.set_num_threads(job.threads)
    device = rank_device(job.device, rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    try:
        dist.init_process_group(backend, init_method=(scratch_dir / _STORE).as_uri(), rank=rank, world_size=job.world,
                                timeout=TIMEOUT)
        group = RankGroup(rank, job.world, device)
        result = job.loop(job.model, job.batches, job.cfg, group=group, **job.kwargs)
        digests = group.digests(job.model)
        if group.main:
            state = {k: v.detach().cpu() for k, v in job.model.state_dict().items()}
            torch.save({"state": state, "steps": result.steps, "resumed_from": result.resumed_from,
                        "history": result.history, "digests": digests}, scratch_dir / _RESULT)
        dist.barrier()  # no rank leaves while another still talks to it
    except LabelFactoryError as exc:
        _error_path(scratch_dir, rank).write_bytes(pickle.dumps(exc))
        raise
    finally:
        if dist.is_initialized():
            gc.collect()  # DDP's reducer sits in reference cycles: free it while its process group lives
            dist.destroy_process_group()


def _rank_failure(exc: Exception, scratch: Path, world: int, name: str) -> LabelFactoryError:
    """The error of a failed rank: its own :class:`LabelFactoryError`, or a :class:`StageError`."""
    rank = getattr(exc, "error_index", None)
    if rank is not None and _error_path(scratch, rank).exists():
        return pickle.loads(_error_path(scratch, rank).read_bytes())
    where = f"{name} training rank {rank} of {world}"
    if isinstance(exc, mp.ProcessExitedException):
        how = f"signal {exc.signal_name}" if exc.signal_name else f"exit code {exc.exit_code}"
        return StageError(f"the rank died ({how}); the other ranks were stopped", where=where,
                          fix=f"a rank killed by the system is often out of memory: lower {name}.frames_per_batch or {name}.ranks; "
                              "rerun to resume from the last checkpoint")
    log.warning("%s failed:%s", where, exc)  # the rank's traceback
    lines = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
    return StageError(f"the rank failed: {lines[-1] if lines else exc}; the other ranks were stopped", where=where,
                      fix=f"the rank's traceback is in the log; rerun with {name}.ranks = 1 to debug it in one process")


def run_ranks(loop: Callable, model: torch.nn.Module, batches: Any, cfg: TrainConfig, *, ranks: int,
              device: torch.device, **kwargs) -> tuple[dict[str, Any], list[str]]:
    """Run ``loop`` (the training loop) in ``ranks`` spawned processes (module doc) and load rank
    0's final weights into ``model`` (left on ``device``, in eval mode). Returns rank 0's result
    record (``steps``, ``resumed_from``, ``history``) and every rank's :func:`params_digest`."""
    name = getattr(model, "kind", "model")
    if multiprocessing.current_process().daemon:
        raise StageError(f"{multiprocessing.current_process().name} is a daemonic process and cannot start {ranks} "
                         "training ranks", where=f"{name}.ranks",
                         fix="start dask workers with DASK_DISTRIBUTED__WORKER__DAEMON=False, or set ranks = 1")
    check_ranks(ranks, device, f"{name}.ranks")
    job = _Job(loop, model.cpu(), batches, cfg, kwargs, device, ranks, torch.get_num_threads())
    try:
        blob = pickle.dumps(job)
    except Exception as exc:
        raise StageError(f"the training cannot be sent to its ranks: {type(exc).__name__}: {exc}", where=f"{name}.ranks",
                         fix="the model, the batches and on_step must be picklable (module-level functions, not "
                             "lambdas), or set ranks = 1") from None
    scratch = Path(tempfile.mkdtemp(prefix="labelfactory-ranks-"))
    context = None
    try:
        context = mp.start_processes(_rank_main, args=(blob, str(scratch)), nprocs=ranks, join=False,
                                     start_method="spawn")
        try:
            while not context.join():
                pass
        except (mp.ProcessRaisedException, mp.ProcessExitedException) as exc:
            raise _rank_failure(exc, scratch, ranks, name) from None
        out = torch.load(scratch / _RESULT, map_location="cpu", weights_only=True)
    finally:
        if context is not None:
            for proc in context.processes:
                if proc.is_alive():
                    proc.terminate()
                    proc.join()
        shutil.rmtree(scratch, ignore_errors=True)
    model.load_state_dict(out.pop("state"))
    model.to(device)
    model.eval()
    digests = out.pop("digests")
    if len(set(digests)) != 1:
        raise StageError(f"the {ranks} ranks ended with different weights", where=f"{name} training",
                         fix="a bug of the data-parallel training: report it, and set ranks = 1 meanwhile")
    return out, digests
