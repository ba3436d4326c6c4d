"""detect2d: open-vocabulary 2D detection on every camera image, prompted with the class names.

One row per detection (schemas.DETECTIONS_2D): frame, camera, pixel box, class, score, detector
name and version. Every class of the split is prompted, seen and unseen alike: they are only
names to a 2D detector. Backends (``detect2d.backend``):

* ``hf``: OWLv2 / OWL-ViT / Grounding DINO through transformers, from a local folder;
* ``file``: detections made elsewhere (COCO JSON + image map, Parquet, SAM3 metadata);
* ``simulated`` (default): projected GT with an explicit noise model; shards carry
  ``labelfactory.simulated = "true"`` and reports built on them must say so;
* ``dataset``: the dataset's own 2D annotations (score 1.0), to measure lifting on GT 2D boxes.

All backends share the post-processing of :func:`labelfactory.detectors.base.finalize`: clip to
the image, ``min_score``, per camera and class NMS at ``nms_iou`` (not for ``dataset``), and a
deterministic order behind ``det_id = "<frame_id>:<camera>:<k>"``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import pyarrow as pa
from pydantic import Field

from labelfactory.classes import CLASSES
from labelfactory.config import Section
from labelfactory.detectors import dataset as dataset_backend
from labelfactory.detectors import file as file_backend
from labelfactory.detectors import simulated as simulated_backend
from labelfactory.detectors.base import Detector2D, finalize
from labelfactory.detectors.file import FileConfig
from labelfactory.detectors.hf import HFConfig
from labelfactory.detectors.simulated import SimulatedConfig
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import DETECTIONS_2D


class Detect2DConfig(Section):
    """The detect2d section. Backend-specific knobs live in ``hf``, ``file`` and ``simulated``."""

    backend: Literal["simulated", "hf", "file", "dataset"] = "simulated"
    #: per camera and class NMS IoU threshold (>= 1 disables NMS).
    nms_iou: float = Field(0.5, ge=0.0, le=1.0)
    #: detections scoring below this are dropped.
    min_score: float = Field(0.1, ge=0.0, le=1.0)
    #: OWL queries: one per (class, template); ``{name}`` is the humanised class name.
    prompt_templates: list[str] = ["a photo of a {name}"]
    #: Grounding DINO caption phrase per class, joined as "a car. a truck. ...".
    caption_template: str = "a {name}"
    #: class -> words used in prompts instead of the humanised class name (e.g. pedestrian: person).
    prompt_names: dict[str, str] = {}
    hf: HFConfig = HFConfig()
    file: FileConfig = FileConfig()
    simulated: SimulatedConfig = SimulatedConfig()


def prompted_classes(config: Any) -> tuple[str, ...]:
    """Every class of the run's split (seen and unseen), in vocabulary order."""
    split = config.classes.split_obj()
    wanted = set(split.seen) | set(split.unseen)
    return tuple(c for c in CLASSES if c in wanted)


def setup(cfg: Detect2DConfig, config: Any, artifacts: dict[str, Path]) -> Detector2D:
    """Build the backend once per shard (loads the model / reads the detections file)."""
    classes = prompted_classes(config)
    if cfg.backend == "simulated":
        return simulated_backend.SimulatedDetector(cfg.simulated, classes)
    if cfg.backend == "hf":
        from labelfactory.detectors.hf import HFDetector

        return HFDetector(cfg.hf, classes, cfg.prompt_templates, cfg.caption_template, cfg.prompt_names)
    if cfg.backend == "file":
        return file_backend.FileDetector(file_backend.load_index(cfg.file), classes)
    from labelfactory.data.adapters import make_adapter

    return dataset_backend.DatasetDetector(make_adapter(config.dataset), classes)


def run_frame(ctx: FrameContext) -> pa.Table:
    cfg: Detect2DConfig = ctx.cfg
    detector: Detector2D = ctx.state if ctx.state is not None else setup(cfg, ctx.config, ctx.artifacts)
    dets = detector.detect(ctx.frame)
    dets = finalize(dets, ctx.frame, min_score=cfg.min_score, nms_iou=cfg.nms_iou if detector.apply_nms else None)
    return dets.to_table(ctx.frame_id, detector.name, detector.version)


def detector_metadata(cfg: Detect2DConfig) -> dict[str, str]:
    """Key/values for each shard's schema metadata: ``detector``, ``simulated`` ("true" only for
    the simulated backend) and backend details (noise knobs, model version, source file and its
    unmatched-image count)."""
    if cfg.backend == "simulated":
        meta = simulated_backend.metadata(cfg.simulated)
    elif cfg.backend == "hf":
        from labelfactory.detectors import hf

        meta = hf.metadata(cfg.hf)
    elif cfg.backend == "file":
        meta = file_backend.metadata(cfg.file)
    else:
        meta = dataset_backend.metadata("adapter annotations_2d")
    return {"backend": cfg.backend, "nms_iou": str(cfg.nms_iou), "min_score": str(cfg.min_score), **meta}


def external_inputs(cfg: Detect2DConfig) -> list[str]:
    """Files the config points at: the imported detections (+ image map) or the model folder."""
    if cfg.backend == "file":
        return [p for p in (cfg.file.path, cfg.file.image_map) if p]
    if cfg.backend == "hf" and cfg.hf.model_path:
        return [cfg.hf.model_path]
    return []


STAGE = Stage(
    name="detect2d",
    version="1",
    kind="map",
    config_type=Detect2DConfig,
    inputs=("ingest",),
    schema=DETECTIONS_2D,
    run_frame=run_frame,
    setup=setup,
    uses=("classes", "dataset"),
    shard_metadata=detector_metadata,
    external_inputs=external_inputs,
    description="open-vocabulary 2D detections per camera image (hf, file, simulated or dataset boxes)",
)
