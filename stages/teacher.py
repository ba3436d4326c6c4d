"""teacher: train the BEVOpen3D teacher (camera BEV, global + seen-guided local streams).

Training frames are the scenes ``holdout`` does not reserve for validation. Per frame:

* **global stream** targets: the mixed pool — seen-class GT (with LiDAR support) plus the
  unseen-class GBS proposals scoring ``>= pseudo_min_score`` that do not overlap seen GT
  (pseudo labels; their classification weight is ``model.unseen_cls_weight``, 0.45);
* **local stream** queries: all GBS proposals (as in ``refine``); a proposal matched to a seen GT
  box by ``match`` (``proposal_id -> gt_id``, best 2D IoU when several) learns that box and class,
  unmatched seen-class ones learn "background", unseen-class ones carry no target (see
  :mod:`labelfactory.models.teacher`); plus ``local_jitter.copies`` randomly jittered copies of
  every seen GT box (:class:`LocalJitter`).

After training, the transfer probes' out-of-fold predictions on the training frames calibrate
what of the local correction unseen classes get (:mod:`labelfactory.models.transfer`; recorded in
``model.json`` under ``transfer``).

Unseen-class GT is never read (``label_policy.seen_gt``; a test pins it). ``model.unseen_classes``
is set from ``classes`` (whatever the section says). Samples are decoded per step from the
frame files; training checkpoints live in the fit work directory, so a killed run resumes
exactly. Artifact: ``model.pt`` + ``model.json`` (classes, config hashes, frame counts, loss curve).
"""

from __future__ import annotations

import functools
import logging
import sys
import zlib
from dataclasses import dataclass

import numpy as np
from pydantic import Field
from rich.console import Console
from rich.progress import track

from labelfactory.classes import NUSCENES, Vocabulary
from labelfactory.config import Section, canonical_hash
from labelfactory.data.frame import Frame
from labelfactory.data.sweep_choice import SweepChoice
from labelfactory.errors import StageError
from labelfactory.geometry.boxes import normalize_yaw
from labelfactory.boxes import Boxes
from labelfactory.label_policy import is_train_frame, pseudo_labels, seen_gt, tables_by_frame
from labelfactory.models import (
    InputSpec, LocalQueries, TeacherConfig, TrainConfig, collate, make_local_queries, make_sample,
)
from labelfactory.models.checkpoint import save_artifact
from labelfactory.models.device import FitSection, gpu_resources
from labelfactory.models.history import history_summary
from labelfactory.models.teacher_decode import out_of_fold
from labelfactory.models.threads import section_threads
from labelfactory.models.train import fit_items
from labelfactory.models.transfer import OutOfFold, TransferCalibration, calibrate
from labelfactory.runtime.stage import FitContext, Stage
from labelfactory.schemas.codecs import read_boxes

_logger = logging.getLogger(__name__)


class TeacherTrainConfig(TrainConfig):
    """The teacher's training loop: at most 800 steps, a checkpoint every 100."""

    steps: int = 800
    checkpoint_every: int = 100


class LocalJitter(Section):
    """Jittered copies of seen GT boxes added as extra local queries (target: the GT box itself).

    GBS errors on seen classes are dominated by class-specific biases (a barrier's long side taken
    as its length, car lengths over-estimated) that a local stream learns by heart and that do not
    transfer to unseen classes; class-independent random errors make it learn to fit boxes to
    the evidence. ``copies`` per GT box; centre noise (m, x/y; a third of it along z), log-size
    noise, yaw noise (rad) and the probability of a heading flip (pi), all zero-mean.

    Off by default: on synthetic novel4 it did not help unseen classes and made held-out errors worse
    (``docs/decisions/0003-local-jitter-off.md``).
    """

    #: jittered copies per seen GT box added as local queries (0 = off).
    copies: int = Field(default=0, ge=0)
    #: standard deviation of the centre noise, metres (x and y; a third of it along z).
    center: float = Field(default=0.4, ge=0.0)
    #: standard deviation of the log-size noise, per axis.
    log_size: float = Field(default=0.15, ge=0.0)
    #: standard deviation of the yaw noise, radians.
    yaw: float = Field(default=0.25, ge=0.0)
    #: probability that a copy's heading is turned a half turn.
    flip: float = Field(default=0.25, ge=0.0, le=1.0)


class TeacherStageConfig(FitSection, SweepChoice):
    """``model``/``train``: the network and the loop (``epochs`` passes over the training frames, at
    most ``train.steps`` steps; 0 = exactly ``train.steps``). ``pseudo_min_score``: unseen GBS
    proposals at or above it join the global targets (0.2: on a separate development dataset,
    synthetic seed 5, unseen proposals under 0.2 were 1-19 % correct at 2 m, above it 52-73 %).
    ``max_seen_overlap``: pseudo labels with a larger BEV IoU with seen GT are dropped.
    ``min_gt_points``: seen GT needs this many LiDAR points to be a global target. Training and the
    probes' calibration run on ``device`` (:mod:`labelfactory.models.device`), the training over
    ``ranks`` processes (:mod:`labelfactory.models.distributed`)."""

    #: the teacher network.
    model: TeacherConfig = TeacherConfig()
    train: TeacherTrainConfig = TeacherTrainConfig()
    #: training frames per step.
    frames_per_batch: int = Field(default=2, ge=1)
    #: passes over the training frames (capped at train.steps; 0 = exactly train.steps).
    epochs: float = Field(default=5.0, ge=0.0)
    pseudo_min_score: float = Field(default=0.2, ge=0.0, le=1.0)
    max_seen_overlap: float = Field(default=0.1, ge=0.0, le=1.0)
    min_gt_points: int = Field(default=1, ge=0)
    #: jittered seen GT boxes as extra local queries (off by default).
    local_jitter: LocalJitter = LocalJitter()
    #: seed of the weight initialisation and of the local jitter.
    seed: int = 0
    #: processes that build training batches ahead of the step (0 = in the training process; the
    #: weights are the same for any count; left out of the cache key at 0).
    loader_workers: int = Field(default=0, ge=0, exclude_if=lambda v: v == 0)


@dataclass
class TeacherItem:
    """One training frame: its global targets and local queries."""

    frame: Frame
    boxes: np.ndarray
    classes: list[str]
    local: LocalQueries


def jittered(gt_boxes: np.ndarray, jitter: LocalJitter, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(jittered boxes (G * copies, 7), index of each one's GT box); noise seeded by ``key``."""
    n = gt_boxes.shape[0] * jitter.copies
    rng = np.random.default_rng(zlib.crc32(key.encode()))
    src = np.repeat(np.arange(gt_boxes.shape[0]), jitter.copies)
    out = gt_boxes[src].copy()
    out[:, :2] += rng.normal(0.0, jitter.center, (n, 2))
    out[:, 2] += rng.normal(0.0, jitter.center / 3, n)
    out[:, 3:6] *= np.exp(rng.normal(0.0, jitter.log_size, (n, 3)))
    out[:, 6] = normalize_yaw(out[:, 6] + rng.normal(0.0, jitter.yaw, n) + np.pi * (rng.random(n) < jitter.flip))
    return out, src


def local_queries(frame: Frame, proposals: Boxes, matches, gt, jitter: LocalJitter | None = None,
                  jitter_gt=None, seed: int = 0, vocabulary: Vocabulary = NUSCENES) -> LocalQueries:
    """Every GBS proposal of the frame as a local query — the same query set the frozen teacher sees
    in ``refine``, so DEC_phi's self-attention context is the same in training and inference — with
    its matched seen GT box (NaN row where unmatched: seen-class proposals learn "background",
    unseen-class ones, never matched, get no local loss), plus ``jitter.copies`` jittered copies of
    each ``jitter_gt`` box, matched to it. Class names are encoded into ``vocabulary`` (the run's)."""
    best: dict[str, tuple[float, str]] = {}
    m = matches.to_pydict()
    for pid, gid, iou in zip(m["proposal_id"], m["gt_id"], m["iou"]):
        if pid and (pid not in best or iou > best[pid][0]):
            best[pid] = (iou, gid)
    row_of = {str(g): i for i, g in enumerate(gt.ids)}
    targets = np.full((len(proposals), 7), np.nan)
    names: list[str | None] = [None] * len(proposals)
    for k, pid in enumerate(proposals.ids):
        hit = best.get(pid)
        if hit is not None and hit[1] in row_of:
            targets[k] = gt.boxes[row_of[hit[1]]]
            names[k] = str(gt.classes[row_of[hit[1]]])
    boxes, classes = proposals.boxes, [*map(str, proposals.classes)]
    if jitter is not None and jitter.copies and jitter_gt is not None and len(jitter_gt):
        extra, src = jittered(jitter_gt.boxes, jitter, f"{seed}:{frame.frame_id}")
        boxes, targets = np.concatenate([boxes, extra]), np.concatenate([targets, jitter_gt.boxes[src]])
        classes += [str(jitter_gt.classes[i]) for i in src]
        names += [str(jitter_gt.classes[i]) for i in src]
    return make_local_queries(boxes, classes, targets, names, where=f"frame {frame.frame_id}", vocabulary=vocabulary)


def training_items(ctx: FitContext[TeacherStageConfig], cfg: TeacherStageConfig) -> list[TeacherItem]:
    split = ctx.split
    frames = [f for f in ctx.frames() if is_train_frame(f, ctx.run_config.holdout)]
    ids = {f.frame_id for f in frames}
    gbs = tables_by_frame(ctx.read("gbs"), ids)
    match = tables_by_frame(ctx.read("match"), ids)
    items = []
    for frame in frames:
        if frame.frame_id not in gbs or frame.frame_id not in match:
            continue  # failed upstream (recorded in _failures.parquet)
        gt = seen_gt(frame, split, min_points=0)  # any matched seen GT box is a local target
        targets = gt.select(gt.num_points >= cfg.min_gt_points)
        proposals = read_boxes(gbs[frame.frame_id], source="gbs")
        pseudo = pseudo_labels(proposals, split, cfg.pseudo_min_score, targets.boxes, cfg.max_seen_overlap)
        items.append(TeacherItem(
            frame, np.concatenate([targets.boxes, pseudo.boxes]), [*map(str, targets.classes), *map(str, pseudo.classes)],
            local_queries(frame, proposals, match[frame.frame_id], gt, cfg.local_jitter, targets, cfg.seed, split.vocabulary),
        ))
    if not items:
        raise StageError("no training frames for the teacher", where="holdout",
                         fix="lower holdout.val_fraction or add scenes; check that gbs and match produced rows")
    return items


def training_sample(item: TeacherItem, sweeps: int | None, spec: InputSpec):
    """The training sample of ``item`` (a module-level function: the ranks of ``ranks > 1`` unpickle it)."""
    return make_sample(item.frame.with_sweeps(sweeps), spec, item.boxes, item.classes, local=item.local)


@section_threads  # training, calibration and model.json under teacher.threads
def fit(ctx: FitContext[TeacherStageConfig]) -> None:
    cfg = ctx.section
    split = ctx.split
    mcfg = cfg.model.with_unseen(split.unseen, split.vocabulary)
    spec = InputSpec.for_teacher(mcfg)
    items = training_items(ctx, cfg)
    model, schedule, log = fit_items(
        mcfg, items, functools.partial(training_sample, sweeps=cfg.sweeps, spec=spec),
        frames_per_batch=cfg.frames_per_batch, train_cfg=cfg.train, epochs=cfg.epochs, seed=cfg.seed, work_dir=ctx.work_dir,
        device=cfg.torch_device("teacher"), precision=cfg.precision, loader_workers=cfg.loader_workers,
        ranks=cfg.fit_ranks("teacher"))
    calibration = transfer_calibration(model, items, lambda it: make_sample(it.frame.with_sweeps(cfg.sweeps), spec, local=it.local),
                                       cfg.frames_per_batch)
    if calibration is not None:
        model.set_transfer(calibration)
    limits = teacher_limits(split.seen, calibration, schedule.steps, len(items))
    for line in limits:
        _logger.warning("teacher: %s", line)
    save_artifact(ctx.out_dir, model, {**({"limits": limits} if limits else {}),
        "seen_classes": list(split.seen), "unseen_classes": list(split.unseen),
        "stage_config_hash": canonical_hash(cfg.model_dump(mode="json")),
        "train_frames": len(items), "global_targets": int(sum(len(it.classes) for it in items)),
        "local_queries": int(sum(len(it.local) for it in items)),
        "local_matched": int(sum(int(it.local.matched.sum()) for it in items)),
        "steps": schedule.steps, "history": history_summary(log.read(), cfg.train.log_every),
        "transfer": None if calibration is None else calibration.to_json(), **cfg.ranks_info(),
    })


#: Below these the teacher is reported as too little trained to help (the defaults train 800 steps).
FEW_STEPS, FEW_FRAMES = 100, 8


def teacher_limits(seen: tuple[str, ...], calibration: TransferCalibration | None, steps: int, frames: int) -> list[str]:
    """One line per reason the teacher cannot improve the unseen pseudo labels (recorded in
    ``model.json`` as ``limits`` and logged by ``run``): a single seen class (no class to hold out,
    so no leave-one-class-out calibration), an all-zero transfer calibration (unseen boxes leave
    ``refine`` as their GBS boxes, up to the global stream), too few steps or training frames."""
    out = []
    if len(seen) < 2:
        out.append(f"one seen class ({', '.join(seen) or 'none'}): no leave-one-class-out calibration is possible, "
                   "so unseen classes get no transferred correction")
    elif calibration is not None and (calibration.center, calibration.size, calibration.yaw) == (0.0, 0.0, 0.0) \
            and calibration.flip_threshold >= 1.0 and calibration.cover_cap == 0.0 and calibration.top_margin < 0:
        out.append("the transfer calibration is all zero (no held-out seen class had enough matched boxes, or no "
                   "correction helped without harm): refine's local boxes of unseen classes are their GBS boxes")
    if steps < FEW_STEPS or frames < FEW_FRAMES:
        out.append(f"trained {steps} steps on {frames} frames (fewer than {FEW_STEPS} steps or {FEW_FRAMES} frames): "
                   "too little to learn corrections worth applying")
    return out


def transfer_calibration(model, items: list[TeacherItem], build, frames_per_batch: int) -> TransferCalibration | None:
    """Calibrate what of the probes' correction unseen classes get from their out-of-fold predictions
    on every training frame (:mod:`labelfactory.models.transfer`); None when the model has no probes
    (unseen classes then get the local stream's own correction)."""
    if model.transfer_probes is None:
        return None
    parts = []
    starts = range(0, len(items), frames_per_batch)
    for start in track(starts, "teacher: transfer calibration", disable=not sys.stderr.isatty(), console=Console(stderr=True)):
        parts.append(out_of_fold(model, collate([build(it) for it in items[start:start + frames_per_batch]])))
    return calibrate(OutOfFold.concat(parts), model.cfg.max_log_scale, vocabulary=model.cfg.vocabulary)


STAGE = Stage(
    name="teacher",
    version="6",
    kind="fit",
    config_type=TeacherStageConfig,
    inputs=("ingest", "gbs", "match"),
    fit=fit,
    uses=("classes", "holdout"),
    resources_for=lambda cfg: gpu_resources(cfg.device, cfg.ranks),  # a GPU per rank unless device = "cpu"
    description="train the BEVOpen3D teacher on seen GT + unseen GBS pseudo labels (train scenes)",
)
