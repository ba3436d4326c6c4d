"""fuse: Triple-Source Label Refinement — the final label pool.

Per frame: the unseen-class proposals of three sources — raw GBS boxes (``gbs``), teacher-refined
GBS boxes (``local``) and the teacher's own global detections (``global``) — are put on one score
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

from labelfactory.config import Section
from labelfactory.geometry.boxes import BOX_COLUMNS
from labelfactory.geometry.iou import bev_iou
from labelfactory.geometry.nms import nms_bev
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import LABELS

SOURCES = ("gbs", "local", "global")


class FuseConfig(Section):
    """Knobs of the fusion. ``sources``: which proposal sets enter the pool."""

    sources: list[str] = list(SOURCES)
    nms_iou: float = Field(default=0.5, gt=0.0, le=1.0)
    nms_mode: str = Field(default="bev", pattern="^(bev|3d)$")
    source_weights: dict[str, float] = {"gbs": 0.85, "local": 1.0, "global": 0.95}
    min_score: float = Field(default=0.05, ge=0.0, le=1.0)
    seen_gt_overlap: float = Field(default=0.1, ge=0.0, le=1.0)  # BEV IoU above which a pseudo label is dropped


def _candidates(ctx: FrameContext, unseen: set[str], sources: list[str]) -> dict[str, np.ndarray]:
    """Unseen-class proposals of every enabled source as columns (boxes (N,7), classes, scores, ...)."""
    boxes, classes, scores, srcs, ids, parents = [], [], [], [], [], []
    if "gbs" in sources:
        g = ctx.inputs["gbs"].to_pydict()
        for i, cls in enumerate(g["class_name"]):
            if cls in unseen:
                boxes.append([g[c][i] for c in BOX_COLUMNS])
                classes.append(cls), scores.append(g["score"][i]), srcs.append("gbs")
                ids.append(g["proposal_id"][i]), parents.append([g["proposal_id"][i]])
    if "refine" in ctx.inputs:
        r = ctx.inputs["refine"].to_pydict()
        for i, cls in enumerate(r["class_name"]):
            if cls in unseen and r["source"][i] in sources:
                boxes.append([r[c][i] for c in BOX_COLUMNS])
                classes.append(cls), scores.append(r["score"][i]), srcs.append(r["source"][i])
                ids.append(r["label_id"][i]), parents.append(list(r["parents"][i] or []))
    return {
        "boxes": np.asarray(boxes, dtype=np.float64).reshape(-1, 7),
        "classes": np.asarray(classes, dtype=object),
        "scores": np.asarray(scores, dtype=np.float64),
        "sources": np.asarray(srcs, dtype=object),
        "ids": ids,
        "parents": parents,
    }


def fuse_frame(ctx: FrameContext) -> pa.Table:
    cfg: FuseConfig = ctx.cfg
    split = ctx.config.classes.split_obj()
    frame = ctx.frame
    cand = _candidates(ctx, set(split.unseen), cfg.sources)
    weights = np.array([cfg.source_weights.get(s, 1.0) for s in cand["sources"]], dtype=np.float64)
    calibrated = cand["scores"] * weights
    keep = np.flatnonzero(calibrated >= cfg.min_score)
    if len(keep):
        kept = nms_bev(cand["boxes"][keep], calibrated[keep], cfg.nms_iou, mode=cfg.nms_mode)
        keep = keep[kept]
    seen_mask = np.array([split.is_seen(c) for c in frame.gt.classes], dtype=bool)
    seen_gt = frame.gt.select(seen_mask)
    if len(keep) and len(seen_gt):
        overlap = bev_iou(cand["boxes"][keep], seen_gt.boxes).max(axis=1)
        keep = keep[overlap <= cfg.seen_gt_overlap]
    rows = []
    for i in range(len(seen_gt)):
        rows.append({"label_id": f"gt:{seen_gt.ids[i]}", "frame_id": frame.frame_id, "class_name": str(seen_gt.classes[i]),
                     **{c: float(seen_gt.boxes[i, j]) for j, c in enumerate(BOX_COLUMNS)}, "score": 1.0, "source": "gt",
                     "vx": float(seen_gt.velocity[i, 0]), "vy": float(seen_gt.velocity[i, 1]), "parents": [str(seen_gt.ids[i])]})
    for k in keep:
        rows.append({"label_id": f"pool:{cand['ids'][k]}", "frame_id": frame.frame_id, "class_name": str(cand["classes"][k]),
                     **{c: float(cand["boxes"][k, j]) for j, c in enumerate(BOX_COLUMNS)}, "score": float(cand["scores"][k]),
                     "source": str(cand["sources"][k]), "vx": float("nan"), "vy": float("nan"), "parents": cand["parents"][k]})
    return pa.Table.from_pylist(rows, schema=LABELS)


STAGE = Stage(
    name="fuse",
    version="1",
    kind="map",
    config_type=FuseConfig,
    inputs=("ingest", "gbs", "refine"),
    schema=LABELS,
    run_frame=fuse_frame,
    description="class-agnostic NMS over GBS + local + global boxes -> the label pool",
)
