"""refine: the frozen teacher's two label sources for unseen classes (rows of ``schemas.LABELS``).

Per frame, one forward pass of the teacher with all the frame's GBS proposals as local queries
(the query set it was trained with); rows are written for the **unseen-class** ones:

* ``source = "local"``: each in-range proposal rectified by the local stream (the return cover and
  box correction that the teacher's transfer calibration validated on held-out seen classes,
  :mod:`labelfactory.models.transfer`), ``parents = [proposal_id]``. Class: ``local_class = "gbs"`` keeps the 2D detector's class,
  ``"teacher"`` takes the teacher's most probable unseen class. Score: ``local_score = "gbs"``
  keeps the GBS score, ``"teacher"`` the teacher's probability of the class, ``"geometric"``
  their geometric mean. Proposals outside the teacher's BEV grid cannot be rectified and are
  left to fuse's raw ``gbs`` source.
* ``source = "global"``: the global stream's detections of unseen classes, best first, at most
  ``global_top_k`` with score ``>= global_min_score``; ``parents = []``.

Defaults (chosen before measuring, see ``labelfactory report pool``): the local stream is
supervised on seen classes only (unmatched unseen-class queries get no local loss), so its class
probabilities for unseen-class boxes are not trained and the defaults keep the GBS class and
score, taking only the teacher's geometry; fuse then prefers the rectified box over its raw parent
(source weights 1.0 vs 0.85). Every score is in [0, 1]. Seen-class proposals and detections are
never written: seen classes are labelled by GT.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import pyarrow as pa
from pydantic import Field

from labelfactory.classes import CLASSES
from labelfactory.boxes import Boxes
from labelfactory.data.sweep_choice import SweepChoice
from labelfactory.models import InputSpec, collate, make_local_queries, make_sample, predict
from labelfactory.models.checkpoint import load_artifact
from labelfactory.models.device import TorchSection, autocast, gpu_resources
from labelfactory.models.inference import model_device
from labelfactory.models.threads import section_threads
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import LABELS
from labelfactory.schemas.codecs import labels_table, read_boxes


class RefineConfig(TorchSection, SweepChoice):
    """How the teacher's boxes become rows (module doc); the teacher runs on ``device``
    (:mod:`labelfactory.models.device`)."""

    #: class of a rectified proposal: "gbs" (the 2D detector's) or "teacher" (its most probable unseen class).
    local_class: Literal["gbs", "teacher"] = "gbs"
    #: score of a rectified proposal: "gbs", "teacher" (its class probability) or "geometric" (their geometric
    #: mean).
    local_score: Literal["gbs", "teacher", "geometric"] = "gbs"
    #: global unseen-class detections written per frame at most (best first).
    global_top_k: int = Field(default=50, ge=0)
    #: global detections scoring below this are not written.
    global_min_score: float = Field(default=0.1, ge=0.0, le=1.0)


def setup(cfg: RefineConfig, config, artifacts):
    split = config.classes.split_obj()
    teacher = load_artifact(artifacts, "teacher", "teacher", split.vocabulary).to(cfg.torch_device("refine"))
    unseen = np.array([split.vocabulary.index[c] for c in split.unseen], dtype=np.int64)
    return teacher, InputSpec.for_teacher(teacher.cfg), unseen


def local_rows(frame_id: str, proposals: Boxes, refined, unseen: np.ndarray, cfg: RefineConfig,
               classes: tuple[str, ...] = CLASSES) -> pa.Table:
    """Rows of the locally rectified unseen proposals; ``unseen`` and the labels index ``classes``."""
    keep = refined.in_range
    probs = refined.class_probs[keep]
    if cfg.local_class == "teacher":
        labels = unseen[np.argmax(probs[:, unseen], axis=1)] if keep.any() else np.zeros(0, np.int64)
    else:
        labels = refined.labels[keep]
    p_class = probs[np.arange(labels.size), labels].astype(np.float64)
    gbs = proposals.scores[keep]
    score = {"gbs": gbs, "teacher": p_class, "geometric": np.sqrt(gbs * p_class)}[cfg.local_score]
    ids = proposals.ids[keep]
    return labels_table(frame_id, refined.boxes[keep], [classes[i] for i in labels], score, "local",
                        [f"local:{p}" for p in ids], [[str(p)] for p in ids])


def global_rows(frame_id: str, detections, unseen: np.ndarray, cfg: RefineConfig,
                classes: tuple[str, ...] = CLASSES) -> pa.Table:
    """Rows of the teacher's global unseen detections; ``unseen`` and the labels index ``classes``."""
    keep = np.flatnonzero(np.isin(detections.labels, unseen) & (detections.scores >= cfg.global_min_score))
    keep = keep[np.argsort(-detections.scores[keep], kind="stable")][: cfg.global_top_k]
    return labels_table(frame_id, detections.boxes[keep], [classes[i] for i in detections.labels[keep]],
                        detections.scores[keep], "global", [f"global:{frame_id}:{k}" for k in range(keep.size)],
                        [[] for _ in keep])


def teacher_pass(teacher, spec, frame, proposals: Boxes):
    """One forward pass of the frozen ``teacher`` on ``frame`` with *all* its GBS ``proposals`` as
    local queries (the teacher was trained with every proposal of a frame as context): the frame's
    prediction (``.refined`` row-aligned with ``proposals``, ``.detections``)."""
    queries = make_local_queries(proposals.boxes, list(proposals.classes), where=f"frame {frame.frame_id}",
                                 vocabulary=teacher.cfg.vocabulary)
    return predict(teacher, collate([make_sample(frame, spec, local=queries)]))[0]


@section_threads
def run_frame(ctx: FrameContext[RefineConfig]) -> pa.Table:
    cfg = ctx.section
    teacher, spec, unseen = ctx.state
    proposals = read_boxes(ctx.inputs["gbs"], source="gbs")
    with autocast(model_device(teacher), cfg.precision):
        pred = teacher_pass(teacher, spec, ctx.frame.with_sweeps(cfg.sweeps), proposals)  # only the unseen-class rows are written
    classes = teacher.cfg.vocabulary.classes
    parts = [global_rows(ctx.frame_id, pred.detections, unseen, cfg, classes)]
    is_unseen = np.isin(proposals.classes, [classes[i] for i in unseen])
    if is_unseen.any():
        parts.insert(0, local_rows(ctx.frame_id, proposals.select(is_unseen), pred.refined.select(is_unseen), unseen, cfg,
                                   classes))
    return pa.concat_tables(parts)


STAGE = Stage(
    name="refine",
    version="5",
    kind="map",
    config_type=RefineConfig,
    inputs=("ingest", "gbs", "teacher"),
    schema=LABELS,
    run_frame=run_frame,
    setup=setup,
    resources_for=lambda cfg: gpu_resources(cfg.device),  # a GPU worker unless device = "cpu"
    description="frozen teacher: locally rectified unseen GBS boxes + global unseen detections",
)
