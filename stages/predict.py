"""predict: the trained student's detections on every frame (rows of ``schemas.LABELS``).

``source = "student"``, ``label_id = "student:<frame_id>:<k>"`` (best first), ``parents = []``;
``vx, vy`` (lidar frame, m/s) when the student regresses velocity (``student.model.with_velocity``),
else NaN; eval and export take each box's attribute from that velocity
(:func:`labelfactory.eval.export.default_attributes`). Frames are read with the LiDAR sweeps the
student trained on (``student.sweeps``). ``score_threshold`` overrides the model's
decoding threshold (mAP wants a low one: the metric integrates over the score ranking).
"""

from __future__ import annotations

import pyarrow as pa
from pydantic import Field

from labelfactory.models import InputSpec, collate, detect, make_sample
from labelfactory.models.checkpoint import load_artifact
from labelfactory.models.device import TorchSection, autocast, gpu_resources
from labelfactory.models.inference import model_device
from labelfactory.models.threads import section_threads
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import LABELS
from labelfactory.schemas.codecs import labels_table


class PredictConfig(TorchSection):
    """``score_threshold``: the decoding threshold. The student runs on ``device``
    (:mod:`labelfactory.models.device`)."""

    score_threshold: float = Field(default=0.05, ge=0.0, le=1.0)


def setup(cfg: PredictConfig, config, artifacts):
    student = load_artifact(artifacts, "student", "student", config.classes.vocabulary_obj()).to(cfg.torch_device("predict"))
    return student, InputSpec.for_student(student.cfg), config.student.sweeps


@section_threads
def run_frame(ctx: FrameContext[PredictConfig]) -> pa.Table:
    student, spec, sweeps = ctx.state
    with autocast(model_device(student), ctx.section.precision):
        sample = make_sample(ctx.frame.with_sweeps(sweeps), spec)
        det = detect(student, collate([sample]), score_threshold=ctx.section.score_threshold)[0]
    names = [student.cfg.vocabulary.classes[i] for i in det.labels.tolist()]
    return labels_table(ctx.frame_id, det.boxes, names, det.scores, "student",
                        [f"student:{ctx.frame_id}:{k}" for k in range(len(det))], [[] for _ in range(len(det))],
                        velocity=det.velocity)


STAGE = Stage(name="predict", version="3", kind="map", config_type=PredictConfig, inputs=("ingest", "student"),
              schema=LABELS, run_frame=run_frame, setup=setup,
              resources_for=lambda cfg: gpu_resources(cfg.device),  # a GPU worker unless device = "cpu"
              description="student inference on every frame")
