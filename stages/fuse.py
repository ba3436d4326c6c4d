"""fuse: Triple-Source Label Refinement — the final label pool.

Per frame: the unseen-class proposals of up to three sources — raw GBS boxes (``gbs``),
teacher-refined GBS boxes (``local``) and the teacher's own global detections (``global``; by
default ``local`` and ``global``, see :class:`FuseConfig`) — are put on one score
scale, reduced by class-agnostic NMS (IoU 0.5 by default, BEV or 3D), stripped of boxes that
overlap seen-class GT (those regions are labelled already), and written together with the seen
GT as the label pool.

Score calibration: a source's scores are multiplied by ``source_weights[source]`` before NMS.
The defaults prefer a rectified box over the raw GBS box it came from when the two overlap
(local 1.0 > gbs 0.85) and keep global detections slightly below local ones (0.95), since a
global detection has no 2D evidence behind it. Each surviving row keeps its original score in
``score`` and its provenance in ``source`` and ``parents``.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from pydantic import Field

from labelfactory.boxes import Boxes, object_array
from labelfactory.config import Section
from labelfactory.geometry.iou import bev_iou
from labelfactory.geometry.nms import nms_bev
from labelfactory.label_policy import seen_gt
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import LABELS
from labelfactory.schemas.codecs import LABELS_CODEC, PROPOSALS_CODEC

SOURCES = ("gbs", "local", "global")


class FuseConfig(Section):
    """Knobs of the fusion. ``sources``: which proposal sets enter the pool; by default the
    rectified ones only (a GBS box next to its rectified version survives NMS as a duplicate when
    the rectification moved it: measured in README, "The label pool")."""

    sources: list[str] = ["local", "global"]
    #: IoU above which class-agnostic NMS drops the lower calibrated-score box.
    nms_iou: float = Field(default=0.5, gt=0.0, le=1.0)
    #: the IoU of that NMS: "bev" (rotated footprint) or "3d".
    nms_mode: str = Field(default="bev", pattern="^(bev|3d)$")
    #: source -> multiplier of its scores before min_score and NMS (a source not listed: 1.0); rows keep their
    #: original score.
    source_weights: dict[str, float] = {"gbs": 0.85, "local": 1.0, "global": 0.95}
    #: proposals whose calibrated score (score x source weight) is below this are dropped.
    min_score: float = Field(default=0.05, ge=0.0, le=1.0)
    seen_gt_overlap: float = Field(default=0.1, ge=0.0, le=1.0)  # BEV IoU above which a pseudo label is dropped


def _candidates(ctx: FrameContext, unseen: set[str], sources: list[str]) -> Boxes:
    """Unseen-class proposals of every enabled source, gbs rows first (fields ``classes``,
    ``scores``, ``sources``, ``ids``, ``parents``)."""
    parts = []
    if "gbs" in sources:
        g = PROPOSALS_CODEC.decode(ctx.inputs["gbs"], where=f"gbs rows of frame {ctx.frame_id}")
        g = g[np.array([c in unseen for c in g.classes], dtype=bool)]
        parts.append(Boxes(g.boxes, classes=g.classes, scores=g.scores, sources=object_array(["gbs"] * len(g)), ids=g.ids,
                           parents=object_array([[p] for p in g.ids])))
    if "refine" in ctx.inputs:
        r = LABELS_CODEC.decode(ctx.inputs["refine"], where=f"refine rows of frame {ctx.frame_id}")
        r = r[np.array([c in unseen and s in sources for c, s in zip(r.classes, r.sources)], dtype=bool)]
        parts.append(Boxes(r.boxes, classes=r.classes, scores=r.scores, sources=r.sources, ids=r.ids,
                           parents=object_array([list(p or []) for p in r.parents])))
    if not parts:
        return Boxes.empty(classes=object, scores=np.float64, sources=object, ids=object, parents=object)
    return Boxes.cat(parts)


def fuse_frame(ctx: FrameContext[FuseConfig]) -> pa.Table:
    cfg, split = ctx.section, ctx.split
    frame = ctx.frame
    cand = _candidates(ctx, set(split.unseen), cfg.sources)
    weights = np.array([cfg.source_weights.get(s, 1.0) for s in cand.sources], dtype=np.float64)
    calibrated = cand.scores * weights
    keep = np.flatnonzero(calibrated >= cfg.min_score)
    if len(keep):
        kept = nms_bev(cand.boxes[keep], calibrated[keep], cfg.nms_iou, mode=cfg.nms_mode)
        keep = keep[kept]
    gt = seen_gt(frame, split, min_points=0)
    if len(keep) and len(gt):
        overlap = bev_iou(cand.boxes[keep], gt.boxes).max(axis=1)
        keep = keep[overlap <= cfg.seen_gt_overlap]
    pool = cand[keep]
    rows = Boxes.cat([
        Boxes(gt.boxes, ids=object_array([f"gt:{i}" for i in gt.ids]), classes=object_array([str(c) for c in gt.classes]),
              scores=np.ones(len(gt)), sources=object_array(["gt"] * len(gt)), velocity=gt.velocity,
              parents=object_array([[str(i)] for i in gt.ids])),
        Boxes(pool.boxes, ids=object_array([f"pool:{i}" for i in pool.ids]), classes=pool.classes, scores=pool.scores,
              sources=pool.sources, velocity=np.full((len(pool), 2), np.nan), parents=pool.parents),
    ])
    return LABELS_CODEC.encode(rows, frame_ids=frame.frame_id)


STAGE = Stage(name="fuse", version="1", kind="map", config_type=FuseConfig, inputs=("ingest", "gbs", "refine"),
              schema=LABELS, run_frame=fuse_frame,
              description="class-agnostic NMS over GBS + local + global boxes -> the label pool")
