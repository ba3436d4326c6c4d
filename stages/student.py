"""student: train the LiDAR-only CenterPoint student on a label pool (train scenes only).

``labels`` picks the training labels, the rows of the open-world ablation:

* ``"seen_gt"``: seen-class GT only (the closed-set baseline; unseen classes stay background);
* ``"gbs"``: seen GT + unseen-class GBS proposals scoring ``>= pseudo_min_score``;
* ``"pool"``: seen GT + the unseen-class pseudo labels of the final pool (``track``: the fused
  pool refined over scenes, or passed through unchanged with ``track.enabled = false``) scoring
  ``>= pseudo_min_score``;
* ``"all_gt"``: the oracle (upper bound, not open-world): the GT of every class, unseen included
  (:func:`labelfactory.label_policy.all_class_gt_reading_unseen`, ``>= min_gt_points``), no pseudo
  labels; the ablation's last row, against which the others' AP_unseen is measured.

Except for ``"all_gt"``, seen GT always comes from the frames (seen classes with
``>= min_gt_points`` LiDAR points), so the variants differ only in their unseen-class labels. Pseudo labels overlapping seen GT (BEV IoU
``> max_seen_overlap``) are dropped; 1.0 keeps them all (the ablation's row (b) does, so that the
GBS row gets no step of the fusion, whose seen-GT overlap removal this is; for ``"pool"`` fuse
has applied it already). With ``model.hpd.enabled`` the teacher's heatmap proposals
(``teacher_heatmaps``) are distilled into the student's heatmap (HPD).

Velocity targets (``model.with_velocity``, :func:`labelfactory.label_policy.training_targets`):
seen GT carries its GT velocity, a pseudo label of the pool the velocity its track gave it (NaN,
unsupervised, where it has none; GBS proposals have none). ``model.unseen_classes`` is set from
``classes``; ``model.time_lag`` from the frames: on when they accumulate past sweeps
(``dataset.sweeps > 1``; ``sweeps`` reads only the newest of them, 1 the keyframe alone), so that
the pillars see each point's time lag; predict reads the frames with the same ``student.sweeps``. Artifact: ``model.pt`` +
``model.json`` (with the counts of targets and of those with a velocity).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from labelfactory.config import canonical_hash
from labelfactory.data.frame import Frame
from labelfactory.data.sweep_choice import SweepChoice
from labelfactory.errors import StageError
from labelfactory.boxes import Boxes
from labelfactory.label_policy import (all_class_gt_reading_unseen, is_train_frame, pseudo_labels, seen_gt,
                                       tables_by_frame, training_targets)
from labelfactory.models import HeatmapProposals, InputSpec, StudentConfig, TrainConfig, make_sample
from labelfactory.models.checkpoint import save_artifact
from labelfactory.models.device import FitSection, gpu_resources
from labelfactory.models.history import history_summary
from labelfactory.models.threads import section_threads
from labelfactory.models.train import fit_items
from labelfactory.runtime.stage import FitContext, Stage
from labelfactory.schemas.codecs import read_boxes

log = logging.getLogger(__name__)


class StudentTrainConfig(TrainConfig):
    """The student's training loop: at most 500 steps, 30 warm-up steps, a checkpoint every 100."""

    steps: int = 500
    warmup_steps: int = 30
    checkpoint_every: int = 100


class StudentStageConfig(FitSection, SweepChoice):
    """The student's training (on ``device``, :mod:`labelfactory.models.device`, over ``ranks``
    processes, :mod:`labelfactory.models.distributed`)."""

    #: the student network.
    model: StudentConfig = StudentConfig()
    #: the training loop.
    train: StudentTrainConfig = StudentTrainConfig()
    #: the unseen-class training labels: "seen_gt" (none), "gbs" (GBS proposals), "pool" (the final pool: track)
    #: or "all_gt" (the oracle upper bound: unseen-class GT itself; reads unseen GT, not open-world).
    labels: Literal["seen_gt", "gbs", "pool", "all_gt"] = "pool"
    #: unseen-class pseudo labels scoring below this are not trained on.
    pseudo_min_score: float = Field(default=0.2, ge=0.0, le=1.0)
    #: pseudo labels with a larger BEV IoU with seen GT are dropped (1.0 keeps them all).
    max_seen_overlap: float = Field(default=0.1, ge=0.0, le=1.0)
    #: seen GT needs this many LiDAR points to be a training label.
    min_gt_points: int = Field(default=1, ge=0)
    #: training frames per step.
    frames_per_batch: int = Field(default=2, ge=1)
    #: passes over the training frames (capped at train.steps; 0 = exactly train.steps).
    epochs: float = Field(default=4.0, ge=0.0)
    #: seed of the weight initialisation.
    seed: int = 0


@dataclass
class StudentItem:
    frame: Frame
    boxes: np.ndarray
    classes: list[str]
    velocity: np.ndarray  # (G, 2) m/s, lidar frame; NaN: no velocity target
    teacher: HeatmapProposals | None


def training_items(ctx: FitContext[StudentStageConfig], cfg: StudentStageConfig, hpd: bool) -> list[StudentItem]:
    split = ctx.split
    if cfg.labels == "all_gt":
        log.warning("student: labels = 'all_gt' trains on the GT of the unseen classes (%s): the oracle upper "
                    "bound, not an open-world result", ", ".join(split.unseen))
    frames = [f.with_sweeps(cfg.sweeps) for f in ctx.frames() if is_train_frame(f, ctx.run_config.holdout)]
    ids = {f.frame_id for f in frames}
    source = {"gbs": "gbs", "pool": "track"}.get(cfg.labels)
    candidates = tables_by_frame(ctx.read(source), ids) if source else {}
    heatmaps = tables_by_frame(ctx.read("teacher_heatmaps"), ids) if hpd else {}
    items = []
    for frame in frames:
        if (source and frame.frame_id not in candidates) or (hpd and frame.frame_id not in heatmaps):
            continue  # failed upstream (recorded in _failures.parquet)
        gt = (all_class_gt_reading_unseen if cfg.labels == "all_gt" else seen_gt)(frame, split, cfg.min_gt_points)
        pseudo = Boxes.empty(classes=object)
        if source:
            pseudo = pseudo_labels(read_boxes(candidates[frame.frame_id], source="gbs"), split,
                                   cfg.pseudo_min_score, gt.boxes, cfg.max_seen_overlap)
        items.append(StudentItem(
            frame, *training_targets(gt, pseudo),
            HeatmapProposals.from_table(heatmaps[frame.frame_id], f"teacher_heatmaps of frame {frame.frame_id}",
                                        split.vocabulary.classes) if hpd else None,
        ))
    if not items:
        raise StageError("no training frames for the student", where="holdout",
                         fix="lower holdout.val_fraction or add scenes; check the upstream stages produced rows")
    return items


def training_sample(item: StudentItem, spec: InputSpec):
    """The training sample of ``item`` (a module-level function: the ranks of ``ranks > 1`` unpickle it)."""
    return make_sample(item.frame, spec, item.boxes, item.classes, velocity=item.velocity, teacher_proposals=item.teacher)


@section_threads  # training and model.json under student.threads
def fit(ctx: FitContext[StudentStageConfig]) -> None:
    cfg = ctx.section
    split = ctx.split
    items = training_items(ctx, cfg, cfg.model.hpd.enabled)
    mcfg = cfg.model.with_unseen(split.unseen, split.vocabulary).with_time_lag(any(it.frame.nsweeps > 1 for it in items))
    spec = InputSpec.for_student(mcfg)
    model, schedule, log = fit_items(
        mcfg, items, functools.partial(training_sample, spec=spec),
        frames_per_batch=cfg.frames_per_batch, train_cfg=cfg.train, epochs=cfg.epochs, seed=cfg.seed, work_dir=ctx.work_dir,
        device=cfg.torch_device("student"), precision=cfg.precision, ranks=cfg.fit_ranks("student"))
    unseen = set(split.unseen)
    save_artifact(ctx.out_dir, model, {
        "labels": cfg.labels, "hpd": mcfg.hpd.enabled, "seen_classes": list(split.seen), "unseen_classes": list(split.unseen),
        "stage_config_hash": canonical_hash(cfg.model_dump(mode="json")), "train_frames": len(items),
        "targets": int(sum(len(it.classes) for it in items)),
        "unseen_targets": int(sum(sum(c in unseen for c in it.classes) for it in items)),
        "velocity_targets": int(sum(np.isfinite(it.velocity).all(axis=1).sum() for it in items)),
        "unseen_velocity_targets": int(sum(sum(c in unseen and np.isfinite(v).all() for c, v in zip(it.classes, it.velocity))
                                           for it in items)),
        "time_lag": mcfg.time_lag, **cfg.ranks_info(),
        "steps": schedule.steps, "history": history_summary(log.read(), cfg.train.log_every),
    })


STAGE = Stage(
    name="student",
    version="3",
    kind="fit",
    config_type=StudentStageConfig,
    inputs=("ingest", "gbs", "track", "teacher_heatmaps"),
    fit=fit,
    uses=("classes", "holdout"),
    resources_for=lambda cfg: gpu_resources(cfg.device, cfg.ranks),  # a GPU per rank unless device = "cpu"
    description="train the LiDAR CenterPoint student on seen GT + a pseudo-label pool (train scenes)",
)
