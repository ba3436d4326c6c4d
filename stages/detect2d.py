"""detect2d: open-vocabulary 2D detection on every camera image, prompted with the class names.

One row per detection (schemas.DETECTIONS_2D): frame, camera, pixel box, class, score, detector
name and version. Every class of the split is prompted, seen and unseen alike: they are only
names to a 2D detector. ``detect2d.backend`` names a backend registered in
:mod:`labelfactory.detectors` (:mod:`~labelfactory.detectors.registry`): ``hf`` (OWLv2 / OWL-ViT /
Grounding DINO from a local folder), ``file`` (detections made elsewhere), ``simulated`` (the
default: projected GT with an explicit noise model; shards carry ``labelfactory.simulated =
"true"``) and ``dataset`` (the dataset's own 2D annotations, score 1.0). Each backend's options
are the ``[detect2d.<backend>]`` sub-table.

All backends share the post-processing of :func:`labelfactory.detectors.base.finalize`: clip to
the image, ``min_score``, per camera and class NMS at ``nms_iou`` (not for ``dataset``), and a
deterministic order behind ``det_id = "<frame_id>:<camera>:<k>"``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import pyarrow as pa
from pydantic import Field, create_model, model_validator

from labelfactory.config import Section
from labelfactory.detectors.base import Detector2D, finalize
from labelfactory.detectors.registry import backends
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import DETECTIONS_2D


class Detect2DKeys(Section):
    """The keys of the detect2d section every backend shares (the prompt keys are read by ``hf``)."""

    #: a registered backend name (:data:`Detect2DConfig` narrows it to the registered names).
    backend: str = "simulated"
    #: per camera and class NMS IoU threshold (>= 1 disables NMS); unset: 0.5, but 1.0 (no NMS) for
    #: the ``file`` backend, whose imported detections have had their detector's own NMS.
    nms_iou: float | None = Field(None, ge=0.0, le=1.0)
    #: detections scoring below this are dropped.
    min_score: float = Field(0.1, ge=0.0, le=1.0)
    #: OWL queries: one per (class, template); ``{name}`` is the humanised class name.
    prompt_templates: list[str] = ["a photo of a {name}"]
    #: Grounding DINO caption phrase per class, joined as "a car. a truck. ...".
    caption_template: str = "a {name}"
    #: class -> words used in prompts instead of the humanised class name (e.g. pedestrian: person).
    prompt_names: dict[str, str] = {}

    @model_validator(mode="after")
    def _backend_nms_default(self):
        if self.nms_iou is None:
            self.nms_iou = 1.0 if self.backend == "file" else 0.5
        return self


#: The detect2d section: ``backend`` (a registered name) and one sub-table per backend with options.
Detect2DConfig = create_model(
    "Detect2DConfig",
    __base__=Detect2DKeys,
    __doc__="The detect2d section: ``backend`` picks a registered backend; ``[detect2d.<backend>]`` holds its options.",
    backend=(Literal[tuple(backends())], "simulated"),
    **{name: (b.config_type, b.config_type()) for name, b in backends().items() if b.config_type is not None},
)


def prompted_classes(config: Any) -> tuple[str, ...]:
    """Every class of the run's split (seen and unseen), in vocabulary order."""
    split = config.classes.split_obj()
    wanted = set(split.seen) | set(split.unseen)
    return tuple(c for c in split.classes if c in wanted)


def setup(cfg: Detect2DConfig, config: Any, artifacts: dict[str, Path]) -> Detector2D:
    """Build the backend once per shard (loads the model / reads the detections file)."""
    return backends()[cfg.backend].build(cfg, prompted_classes(config), config)


def run_frame(ctx: FrameContext[Detect2DConfig]) -> pa.Table:
    cfg = ctx.section
    detector: Detector2D = ctx.state if ctx.state is not None else setup(cfg, ctx.run_config, ctx.artifacts)
    dets = detector.detect(ctx.frame)
    dets = finalize(dets, ctx.frame, min_score=cfg.min_score, nms_iou=cfg.nms_iou if detector.apply_nms else None)
    return dets.to_table(ctx.frame_id, detector.name, detector.version)


def detector_metadata(cfg: Detect2DConfig) -> dict[str, str]:
    """Key/values for each shard's schema metadata: ``backend``, ``nms_iou``, ``min_score`` and the
    backend's own (``detector``, ``simulated`` = "true" only for simulated detections, details such
    as noise knobs, model version, source file and its unmatched-image count)."""
    meta = backends()[cfg.backend].metadata(cfg)
    return {"backend": cfg.backend, "nms_iou": str(cfg.nms_iou), "min_score": str(cfg.min_score), **meta}


def external_inputs(cfg: Detect2DConfig) -> list[str]:
    """Files the backend reads (imported detections + image map, the model folder), for freshness."""
    return backends()[cfg.backend].external_inputs(cfg)


STAGE = Stage(name="detect2d", version="1", kind="map", config_type=Detect2DConfig, inputs=("ingest",),
              schema=DETECTIONS_2D, run_frame=run_frame, setup=setup, uses=("classes", "dataset"),
              shard_metadata=detector_metadata, external_inputs=external_inputs,
              resources_for=lambda cfg: backends()[cfg.backend].resources(cfg),  # hf off the CPU: a GPU worker
              description="open-vocabulary 2D detections per camera image (hf, file, simulated or dataset boxes)")
