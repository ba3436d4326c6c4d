"""teacher_heatmaps: the frozen teacher's top-K heatmap proposals per frame (HPD targets).

A heatmap proposal is a local maximum of a class heatmap (see :mod:`labelfactory.models.hpd`):
its BEV centre ``x, y`` (the peak cell's centre, metres, lidar frame), class, peak confidence and
the full class-probability vector at that cell. Rows follow ``schemas.HEATMAP_PROPOSALS``; the
student stage turns them back into :class:`~labelfactory.models.HeatmapProposals` with
:func:`proposals_from_table`. Proposals of every class are kept: HPD distils the teacher's whole
heatmap, seen and unseen channels alike.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from pydantic import Field

from labelfactory.classes import CLASS_INDEX, CLASSES
from labelfactory.config import Section
from labelfactory.learning import load_artifact
from labelfactory.models import HeatmapProposals, InputSpec, collate, make_sample
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import HEATMAP_PROPOSALS


class TeacherHeatmapsConfig(Section):
    """``k``: proposals per frame (HPD's K); ``min_score``: drop peaks at or below this confidence."""

    k: int = Field(default=100, ge=1)
    min_score: float = Field(default=0.0, ge=0.0, le=1.0)


def setup(cfg: TeacherHeatmapsConfig, config, artifacts):
    teacher = load_artifact(artifacts, "teacher", "teacher")
    return teacher, InputSpec.for_teacher(teacher.cfg)


def proposals_table(frame_id: str, proposals: HeatmapProposals, min_score: float = 0.0) -> pa.Table:
    arrays = proposals.to_numpy()
    keep = arrays["scores"] > min_score
    centers, probs = arrays["centers"][keep], arrays["probs"][keep]
    return pa.table({
        "frame_id": [frame_id] * int(keep.sum()),
        "x": centers[:, 0].astype(np.float32),
        "y": centers[:, 1].astype(np.float32),
        "class_name": [CLASSES[i] for i in arrays["labels"][keep]],
        "score": arrays["scores"][keep].astype(np.float32),
        "probs": pa.FixedSizeListArray.from_arrays(pa.array(probs.reshape(-1).astype(np.float32)), len(CLASSES)),
    }, schema=HEATMAP_PROPOSALS)


def proposals_from_table(tbl: pa.Table) -> HeatmapProposals:
    """Inverse of :func:`proposals_table` (one frame's rows)."""
    n = tbl.num_rows

    def column(name: str) -> np.ndarray:
        return np.array(tbl.column(name).to_numpy(zero_copy_only=False), dtype=np.float32).reshape(n)

    probs = np.array(tbl.column("probs").combine_chunks().flatten().to_numpy(zero_copy_only=False), dtype=np.float32)
    labels = np.array([CLASS_INDEX[c] for c in tbl.column("class_name").to_pylist()], dtype=np.int64)
    return HeatmapProposals.from_numpy(np.stack([column("x"), column("y")], axis=1), probs.reshape(n, len(CLASSES)), labels,
                                       column("score"))


def run_frame(ctx: FrameContext) -> pa.Table:
    cfg: TeacherHeatmapsConfig = ctx.cfg
    teacher, spec = ctx.state
    pred = teacher.predict(collate([make_sample(ctx.frame, spec)]), num_proposals=cfg.k)[0]
    return proposals_table(ctx.frame_id, pred.proposals, cfg.min_score)


STAGE = Stage(
    name="teacher_heatmaps",
    version="1",
    kind="map",
    config_type=TeacherHeatmapsConfig,
    inputs=("ingest", "teacher"),
    schema=HEATMAP_PROPOSALS,
    run_frame=run_frame,
    setup=setup,
    resources={"GPU": 1},  # torch: runs on GPU workers when the cluster has them, anywhere otherwise
    description="the frozen teacher's top-K heatmap proposals per frame (for HPD)",
)
