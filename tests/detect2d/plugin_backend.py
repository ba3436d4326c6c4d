"""A throwaway detector backend registered from outside :mod:`labelfactory.detectors`, through
``LABELFACTORY_DETECTOR_MODULES``: one box per camera at ``[detect2d.constant] box`` with its class
and score. It shows that a new backend is one module: a config type, a builder, metadata."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from labelfactory.data.frame import Frame
from labelfactory.detectors.base import Detections2D
from labelfactory.detectors.registry import Backend


class ConstantConfig(BaseModel):
    """The constant backend: the one box every camera gets."""

    model_config = ConfigDict(extra="forbid")

    #: the box, x1 y1 x2 y2 pixels.
    box: list[float] = [10.0, 10.0, 50.0, 40.0]
    #: its class.
    class_name: str = "car"
    #: its score.
    score: float = 0.9


class ConstantDetector:
    name = "constant"
    version = "1"
    apply_nms = True

    def __init__(self, cfg: ConstantConfig, classes: tuple[str, ...]):
        self.cfg = cfg
        self.classes = tuple(classes)

    def detect(self, frame: Frame) -> Detections2D:
        return Detections2D.concat([Detections2D.for_camera(c.name, [self.cfg.box], [self.cfg.score], [self.cfg.class_name])
                                    for c in frame.cameras])


BACKEND = Backend("constant", lambda section, classes, config: ConstantDetector(section.constant, classes),
                  lambda section: {"detector": "constant", "simulated": "false"}, ConstantConfig, nms_iou=0.7)
