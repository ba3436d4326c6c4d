"""teacher_heatmaps: the frozen teacher's top-K heatmap proposals per frame (HPD targets).

A heatmap proposal is a local maximum of a class heatmap (see :mod:`labelfactory.models.hpd`):
its BEV centre ``x, y`` (the peak cell's centre, metres, lidar frame), class, peak confidence and
the full class-probability vector at that cell (one value per class of the run's vocabulary,
in its order). Rows follow ``schemas.HEATMAP_PROPOSALS``
(``HeatmapProposals.to_table``); the student stage reads them back with
``HeatmapProposals.from_table``. Proposals of every class are kept: HPD distils the teacher's
whole heatmap, seen and unseen channels alike.
"""

from __future__ import annotations

import pyarrow as pa
from pydantic import Field

from labelfactory.data.sweep_choice import SweepChoice
from labelfactory.models import InputSpec, collate, make_sample, predict
from labelfactory.models.checkpoint import load_artifact
from labelfactory.models.device import TorchSection, autocast, gpu_resources
from labelfactory.models.inference import model_device
from labelfactory.models.threads import section_threads
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import HEATMAP_PROPOSALS


class TeacherHeatmapsConfig(TorchSection, SweepChoice):
    """``k``: proposals per frame (HPD's K); ``min_score``: drop peaks at or below this confidence.
    The teacher runs on ``device`` (:mod:`labelfactory.models.device`)."""

    k: int = Field(default=100, ge=1)
    min_score: float = Field(default=0.0, ge=0.0, le=1.0)


def setup(cfg: TeacherHeatmapsConfig, config, artifacts):
    teacher = load_artifact(artifacts, "teacher", "teacher", config.classes.vocabulary_obj()).to(cfg.torch_device("teacher_heatmaps"))
    return teacher, InputSpec.for_teacher(teacher.cfg)


@section_threads
def run_frame(ctx: FrameContext[TeacherHeatmapsConfig]) -> pa.Table:
    cfg = ctx.section
    teacher, spec = ctx.state
    with autocast(model_device(teacher), cfg.precision):
        pred = predict(teacher, collate([make_sample(ctx.frame.with_sweeps(cfg.sweeps), spec)]), num_proposals=cfg.k)[0]
    return pred.proposals.to_table(ctx.frame_id, cfg.min_score, teacher.cfg.vocabulary.classes)


STAGE = Stage(name="teacher_heatmaps", version="3", kind="map", config_type=TeacherHeatmapsConfig,
              inputs=("ingest", "teacher"), schema=HEATMAP_PROPOSALS, run_frame=run_frame, setup=setup,
              resources_for=lambda cfg: gpu_resources(cfg.device),  # a GPU worker unless device = "cpu"
              description="the frozen teacher's top-K heatmap proposals per frame (for HPD)")
