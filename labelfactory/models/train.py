"""A generic, seeded, resumable CPU training loop for the teacher and the student.

``train(model, batches, cfg, work_dir=...)`` runs ``cfg.steps`` AdamW steps of
``model.training_loss(batch, step)`` (a :class:`~labelfactory.models.losses.LossResult`; its parts are
logged as floats) on ``device``: the model is moved there once, every batch (built on the host) in
one copy per step, optionally under ``precision`` autocast (:mod:`labelfactory.models.device`).
Reproducibility: the batch order is a function of
``(cfg.seed, epoch)`` only, the learning rate a function of the step only, deterministic algorithms
are switched on for the run, and checkpoints carry the optimizer and RNG states, so an interrupted run
resumed from its last checkpoint continues exactly as an uninterrupted one. The intra-op thread count
is the caller's (a stage fixes it, :mod:`labelfactory.models.threads`); a checkpoint written under
another count is not resumed (:func:`~labelfactory.models.threads.check_resume`). With ``ranks > 1``
the same loop runs in that many data-parallel processes (:mod:`labelfactory.models.distributed`).
"""

from __future__ import annotations

import functools
import math
import sys
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from labelfactory.errors import StageError
from labelfactory.progress import LineProgress
from labelfactory.models.batch import Batch
from labelfactory.models.checkpoint import Model, build_model, checkpoint_path, load_latest_checkpoint, save_checkpoint
from labelfactory.models.config import TrainConfig
from labelfactory.models.device import Precision, autocast
from labelfactory.models.distributed import RankGroup, rank_schedule, run_ranks
from labelfactory.models.history import HistoryLog
from labelfactory.models.loader import step_batches
from labelfactory.models.schedule import FrameBatches, training_schedule
from labelfactory.models.threads import check_resume

BatchSource = Sequence[Batch] | Callable[[int], Batch]


@dataclass
class TrainResult:
    """``steps``: completed steps; ``resumed_from``: the checkpoint step resumed from (None = fresh);
    ``history``: per-step loss parts of the steps run in this call (``loss`` = the total; with
    several ranks, the mean over them); ``rank_digests``: with several ranks, each rank's
    :func:`~labelfactory.models.distributed.params_digest` at the end (all equal), else empty."""

    steps: int
    resumed_from: int | None
    history: list[dict[str, float]] = field(default_factory=list)
    rank_digests: tuple[str, ...] = ()


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up over ``warmup_steps``, then cosine decay to ``min_lr_ratio`` at ``steps``."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(cfg.steps - cfg.warmup_steps, 1)
    t = min((step - cfg.warmup_steps) / span, 1.0)
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))


def batch_for_step(batches: BatchSource, step: int, seed: int) -> Batch:
    """The batch of ``step``: a seeded permutation per epoch of a sequence, or ``batches(step)``."""
    if callable(batches):
        return batches(step)
    n = len(batches)
    if n == 0:
        raise ValueError("no training batches")
    epoch, pos = divmod(step, n)
    gen = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return batches[int(torch.randperm(n, generator=gen)[pos])]


@contextmanager
def deterministic() -> Iterator[None]:
    """Switch on ``torch.use_deterministic_algorithms`` for the block, restoring the previous settings.

    Filling fresh tensors with NaN (a debugging aid of deterministic mode) is turned off: it costs
    about a sixth of a CPU training step and changes no result.
    """
    import torch.utils.deterministic as det

    before, fill_before = torch.are_deterministic_algorithms_enabled(), det.fill_uninitialized_memory
    torch.use_deterministic_algorithms(True)
    det.fill_uninitialized_memory = False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before)
        det.fill_uninitialized_memory = fill_before


def clip_groups(model) -> list[list[torch.nn.Parameter]]:
    """Parameter groups whose gradient norms are clipped separately: the model's
    ``grad_clip_groups()`` when it has one (auxiliary heads that must not scale the main model's
    steps), else all parameters together."""
    groups = getattr(model, "grad_clip_groups", None)
    return groups() if groups is not None else [list(model.parameters())]


class _LineBar:
    """The rich bar's ``update`` on :class:`~labelfactory.progress.LineProgress` (off a terminal)."""

    def __init__(self, lines: LineProgress):
        self.lines = lines

    def update(self, task, advance: int = 1, losses: str | None = None) -> None:
        self.lines.update(advance, losses)


@contextmanager
def _progress_bar(enabled: bool, total: int, done: int, name: str):
    """A rich bar on a terminal, steady progress lines elsewhere; nothing when not ``enabled``."""
    if not enabled:
        yield None, None
        return
    if not sys.stderr.isatty():
        yield _LineBar(LineProgress(name, total, done)), None
        return
    console = Console(stderr=True)
    with Progress(
        TextColumn(f"[bold]{name}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[losses]}"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False,
    ) as bar:
        yield bar, bar.add_task(name, total=total, completed=done, losses="")


def train(
    model: Model,
    batches: BatchSource,
    cfg: TrainConfig,
    *,
    work_dir: str | Path | None = None,
    progress: bool = False,
    on_step: Callable[[int, dict[str, float]], None] | None = None,
    stop_after: int | None = None,
    device: torch.device | str = "cpu",
    precision: Precision = "fp32",
    loader_workers: int = 0,
    ranks: int = 1,
) -> TrainResult:
    """Train ``model`` in place for ``cfg.steps`` steps (resuming from ``work_dir``'s last good checkpoint).

    ``batches``: a sequence of batches (visited in a seeded order) or ``step -> Batch``. ``work_dir``:
    where checkpoints go every ``cfg.checkpoint_every`` steps and at the end (None = no checkpoints).
    ``progress``: show the losses (a rich bar on a terminal, a line every few seconds elsewhere).
    ``on_step(step, parts)`` is called after every step.
    ``stop_after``: stop after this many completed steps (a deliberate interruption, for tests and
    time-boxed runs); the schedule still spans ``cfg.steps``. ``device`` / ``precision``: where the
    steps run and their autocast (module doc). ``loader_workers``: batches built in that many worker
    processes ahead of the step (:func:`~labelfactory.models.loader.step_batches`; 0 = here, when
    asked; the results are the same). ``ranks``: the steps run in that many DDP processes, each
    step on ``ranks`` batches (:mod:`labelfactory.models.distributed`; 1 = here). The model is left
    in eval mode, on ``device``.
    """
    device = torch.device(device)
    options = dict(work_dir=work_dir, progress=progress, on_step=on_step, stop_after=stop_after, precision=precision,
                   loader_workers=loader_workers)
    if ranks == 1:
        return _train_loop(model, batches, cfg, device=device, **options)
    out, digests = run_ranks(_train_loop, model, batches, cfg, ranks=ranks, device=device, **options)
    return TrainResult(**out, rank_digests=tuple(digests))


def _train_loop(
    model: Model, batches: BatchSource, cfg: TrainConfig, *, work_dir: str | Path | None, progress: bool,
    on_step: Callable[[int, dict[str, float]], None] | None, stop_after: int | None, device: torch.device | None = None,
    precision: Precision, loader_workers: int, group: RankGroup | None = None,
) -> TrainResult:
    """:func:`train`'s loop, in this process (``group`` None) or as one DDP rank of ``group`` (on its
    device; rank 0 alone checkpoints, reports progress and calls ``on_step``)."""
    device = group.device if group is not None else device
    main = group is None or group.main
    model.to(device)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, resumed = 0, None
    if work_dir is not None:
        Path(work_dir).mkdir(parents=True, exist_ok=True)
        ckpt = load_latest_checkpoint(work_dir, model)
        if ckpt is not None:
            check_resume(ckpt, str(checkpoint_path(work_dir, int(ckpt["step"]))))
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            torch.set_rng_state(ckpt["torch_rng"])
            start = resumed = int(ckpt["step"])
            if progress and main:
                name = getattr(model, "kind", "model")
                print(f"[{name}] resumed from step {resumed} of {cfg.steps}", file=sys.stderr, flush=True)
    if resumed is None:
        torch.manual_seed(cfg.seed)
    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    result = TrainResult(steps=start, resumed_from=resumed)
    name = getattr(model, "kind", "model")
    source = batches if callable(batches) else functools.partial(batch_for_step, batches, seed=cfg.seed)
    loader_seed = cfg.seed
    loss_of = model.training_loss
    if group is not None:
        source, loader_seed, loss_of = group.shard(source), group.loader_seed(cfg.seed), group.wrap(model)
    built = step_batches(source, start, end, workers=loader_workers, seed=loader_seed, pin_memory=device.type == "cuda")
    with deterministic(), _progress_bar(progress and main, cfg.steps, start, name) as (bar, task), closing(built):
        for step, host_batch in zip(range(start, end), built):
            for param_group in optimizer.param_groups:
                param_group["lr"] = cfg.lr * lr_factor(step, cfg)
            batch = host_batch.to(device)
            if group is not None:
                group.reseed(cfg.seed, step)
            with autocast(device, precision):
                loss, named = loss_of(batch, step)
            if group is None:
                total, parts = loss, {k: float(v) for k, v in named.items()}
            else:
                total, parts = group.mean_parts(loss, named)
            if not torch.isfinite(total):
                raise StageError(f"{name} loss is {float(total)} (parts {parts})", where=f"{name} training step {step}",
                                 fix="lower the learning rate or check the training labels for degenerate boxes")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                for params in clip_groups(model):
                    torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            optimizer.step()
            parts = {"loss": float(total.detach()), **parts}
            result.history.append(parts)
            result.steps = step + 1
            if on_step is not None and main:
                on_step(step, parts)
            if bar is not None:
                fields = {}
                if step == start or (step + 1) % max(cfg.log_every, 1) == 0:
                    fields["losses"] = " ".join(f"{k}={v:.3f}" for k, v in parts.items())
                bar.update(task, advance=1, **fields)
            if main and work_dir is not None and (step + 1 == end or (step + 1) % max(cfg.checkpoint_every, 1) == 0):
                save_checkpoint(work_dir, step + 1, model, optimizer, cfg.keep_checkpoints)
    model.eval()
    return result


def fit_items(
    model_cfg, items: Sequence, build: Callable, *, frames_per_batch: int, train_cfg: TrainConfig, epochs: float,
    seed: int, work_dir: str | Path, device: torch.device | str = "cpu", precision: Precision = "fp32",
    loader_workers: int = 0, ranks: int = 1,
) -> tuple[Model, TrainConfig, HistoryLog]:
    """A fit stage's training: the model of ``model_cfg`` built with ``seed`` and trained in place on
    ``items`` (``build(item)`` makes an item's sample; ``frames_per_batch`` items per step,
    :class:`~labelfactory.models.schedule.FrameBatches` seeded by ``train_cfg.seed``) for ``epochs``
    passes, at most ``train_cfg.steps`` steps (:func:`~labelfactory.models.schedule.training_schedule`),
    resumable from ``work_dir``, where the losses are logged too, with progress on stderr (a bar on a
    terminal, steady lines elsewhere), on ``device`` at ``precision``, the samples built by
    ``loader_workers`` processes per rank, over ``ranks`` DDP processes (:func:`train`; the same
    epochs in ``1 / ranks`` of the steps, :func:`~labelfactory.models.distributed.rank_schedule`;
    ``build`` must then be picklable). Returns the model (on ``device``), the schedule it ran and
    the loss log."""
    batches = FrameBatches(items, build, frames_per_batch, train_cfg.seed)
    schedule = rank_schedule(training_schedule(train_cfg, epochs, batches.batches_per_epoch), ranks)
    model = build_model(model_cfg, seed=seed)
    log = HistoryLog(work_dir)
    train(model, batches, schedule, work_dir=work_dir, progress=True, on_step=log, device=device, precision=precision,
          loader_workers=loader_workers, ranks=ranks)
    return model, schedule, log
