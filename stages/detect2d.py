"""detect2d: open-vocabulary 2D detection on every camera image, prompted with the class names.

One row per detection (schemas.DETECTIONS_2D): frame, camera, pixel box, class, score, detector
name and version. Every class of the split is prompted, seen and unseen alike: they are only
names to a 2D detector. ``detect2d.backend`` names a backend registered in
:mod:`labelfactory.detectors` (:mod:`~labelfactory.detectors.registry`): ``hf`` (OWLv2 / OWL-ViT /
Grounding DINO from a local folder), ``file`` (detections made elsewhere), ``simulated`` (the
default: projected GT with an explicit noise model; shards carry ``labelfactory.simulated =
"true"``) and ``dataset`` (the dataset's own 2D annotations, score 1.0). The section is the
selected backend's (:mod:`labelfactory.detectors.section`); its options are ``[detect2d.<backend>]``.

All backends share the post-processing of :func:`labelfactory.detectors.base.finalize`: keep the
prompted classes, clip to the image, ``min_score``, per camera and class NMS at ``nms_iou`` (not
for ``dataset``), and a deterministic order behind ``det_id = "<frame_id>:<camera>:<k>"``. What it
drops is counted per reason and class in each shard's ``labelfactory.dropped`` metadata.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pyarrow as pa

from labelfactory.detectors.base import Detector2D, finalize
from labelfactory.detectors.registry import backends
from labelfactory.detectors.section import Detect2DConfig
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import DETECTIONS_2D


def prompted_classes(config: Any) -> tuple[str, ...]:
    """Every class of the run's split (seen and unseen), in vocabulary order."""
    split = config.classes.split_obj()
    wanted = set(split.seen) | set(split.unseen)
    return tuple(c for c in split.classes if c in wanted)


def setup(cfg: Detect2DConfig, config: Any, artifacts: dict[str, Path], adapter: Any = None) -> Detector2D:
    """Build the backend once per shard (loads the model / reads the detections file); ``adapter``:
    the dataset adapter of the shard's frames, passed on to a backend that reads it."""
    backend = backends()[cfg.backend]
    extra = {"adapter": adapter} if backend.reads_adapter else {}
    return backend.build(cfg, prompted_classes(config), config, **extra)


def run_frame(ctx: FrameContext[Detect2DConfig]) -> pa.Table:
    cfg = ctx.section
    detector: Detector2D = ctx.state if ctx.state is not None else setup(cfg, ctx.run_config, ctx.artifacts)
    dets = finalize(detector.detect(ctx.frame), ctx.frame, min_score=cfg.min_score,
                    nms_iou=cfg.nms_iou if detector.apply_nms else None, classes=detector.classes,
                    count=ctx.count_dropped)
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
              reads_adapter=lambda cfg: backends()[cfg.backend].reads_adapter,  # dataset: 2D boxes of the adapter
              description="open-vocabulary 2D detections per camera image (hf, file, simulated or dataset boxes)")
