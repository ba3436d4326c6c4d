"""The dataset's own 2D annotations as detections (score 1.0).

nuScenes-info ``cam_instances`` and KITTI ``label_2`` boxes come through the adapter's
``annotations_2d(frame_id)``. They are GT-derived, so lifting measured on them isolates the 3D
side from 2D detector errors. NMS is not applied: annotations are distinct objects by definition.
"""

from __future__ import annotations

import numpy as np

from labelfactory.classes import NUSCENES, Vocabulary
from labelfactory.data.adapters import make_adapter
from labelfactory.data.frame import Frame
from labelfactory.detectors.base import Detections2D
from labelfactory.detectors.registry import Backend
from labelfactory.errors import DataError

_KEYS = ("camera", "x1", "y1", "x2", "y2", "class_name")


def annotations_to_detections(annotations: list[dict], where: str, vocabulary: Vocabulary = NUSCENES) -> Detections2D:
    """Validate adapter annotations (classes of ``vocabulary``), all of them; ``finalize`` keeps
    (and counts the rest of) the prompted classes. ``where`` names the frame."""
    if not annotations:
        return Detections2D.empty()
    for k, ann in enumerate(annotations):
        missing = [key for key in _KEYS if key not in ann]
        if missing:
            raise DataError(f"2D annotation {k} lacks keys {missing} (has {sorted(ann)})", where=where,
                            fix="the adapter's annotations_2d must return dicts with camera, x1, y1, x2, y2, "
                                "class_name")
        vocabulary.check(ann["class_name"], where=where)
    boxes = np.array([[a["x1"], a["y1"], a["x2"], a["y2"]] for a in annotations], dtype=np.float64)
    bad = ~np.all(np.isfinite(boxes), axis=1) | (boxes[:, 2] <= boxes[:, 0]) | (boxes[:, 3] <= boxes[:, 1])
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise DataError(f"{int(bad.sum())} 2D annotations have non-finite or empty boxes "
                        f"(first: #{k} {boxes[k].tolist()})",
                        where=where, fix="fix the dataset's 2D boxes (x2 > x1, y2 > y1) or drop the frame")
    cls = np.array([a["class_name"] for a in annotations], dtype=object)
    cams = np.array([a["camera"] for a in annotations], dtype=object)
    return Detections2D(cams, boxes, np.ones(len(annotations)), cls)


class DatasetDetector:
    """:class:`~labelfactory.detectors.base.Detector2D` over ``adapter.annotations_2d``."""

    apply_nms = False
    version = "gt"

    def __init__(self, adapter, classes: tuple[str, ...], vocabulary: Vocabulary = NUSCENES):
        self.adapter = adapter
        self.classes = tuple(classes)
        self.vocabulary = vocabulary
        self.name = f"dataset:{getattr(adapter, 'name', type(adapter).__name__)}"

    def detect(self, frame: Frame) -> Detections2D:
        where = f"frame {frame.frame_id} (dataset {getattr(self.adapter, 'name', '?')} 2D annotations)"
        return annotations_to_detections(self.adapter.annotations_2d(frame.frame_id), where, self.vocabulary)


def metadata(dataset_kind: str) -> dict[str, str]:
    return {"detector": "dataset", "simulated": "false", "gt_derived": "true",
            "detector_note": f"2D boxes are the dataset's own annotations ({dataset_kind}), score 1.0"}


def _build(section, classes: tuple[str, ...], config, adapter=None) -> DatasetDetector:
    """Over ``adapter``: in a run, the driver's adapter of the shard's frames (a nuscenes-info
    worker never opens the ``.pkl``); outside one (None), the adapter built from ``config.dataset``."""
    vocabulary = config.classes.vocabulary_obj()
    return DatasetDetector(adapter if adapter is not None else make_adapter(config.dataset, vocabulary), classes,
                           vocabulary)


BACKEND = Backend("dataset", _build, lambda section: metadata("adapter annotations_2d"), reads_adapter=True)
