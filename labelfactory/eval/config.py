"""Configuration of the nuScenes detection metric (nuscenes-devkit 1.2.0).

Mirrors ``nuscenes/eval/detection/configs/detection_cvpr_2019.json`` (the constants are in
:mod:`labelfactory.eval.constants`); see ``docs/nuscenes-eval.md`` for the
semantics.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

from labelfactory.classes import CLASSES
from labelfactory.errors import ConfigError
from labelfactory.eval.constants import CVPR_2019_CLASS_RANGE
from labelfactory.eval.matching import DISTANCE_FUNCTIONS


@dataclass(frozen=True)
class DetectionConfig:
    """Settings of the detection metric (devkit ``DetectionConfig``).

    ``class_range``: metres per class, boxes at ``ego_dist >= range`` are filtered out.
    ``dist_fcn``: name of a matching distance in :data:`labelfactory.eval.matching.DISTANCE_FUNCTIONS`
    (``"center_distance"`` for the official metric, ``"iou_3d"`` for 1 - 3D IoU).
    ``dist_ths``: matching thresholds (a prediction matches when distance < threshold).
    ``dist_th_tp``: the threshold whose matches define the TP errors.
    ``min_recall`` / ``min_precision``: the low-recall / low-precision clip of AP and TP errors.
    ``max_boxes_per_sample``: the devkit refuses submissions with more boxes in one sample.
    ``mean_ap_weight``: weight of mAP in NDS.
    """

    class_range: Mapping[str, float] = field(default_factory=lambda: dict(CVPR_2019_CLASS_RANGE))
    dist_fcn: str = "center_distance"
    dist_ths: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    dist_th_tp: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = 500
    mean_ap_weight: int = 5

    def __post_init__(self) -> None:
        where = "eval config"
        missing = [c for c in CLASSES if c not in self.class_range]
        unknown = [c for c in self.class_range if c not in CLASSES]
        if missing or unknown:
            raise ConfigError(
                f"class_range must give a range for exactly the 10 detection classes "
                f"(missing {missing}, unknown {unknown})",
                where=where,
                fix="start from DetectionConfig.cvpr_2019().class_range and change values only",
            )
        if self.dist_fcn not in DISTANCE_FUNCTIONS:
            raise ConfigError(f"unknown dist_fcn {self.dist_fcn!r}", where=where,
                              fix=f"use one of {sorted(DISTANCE_FUNCTIONS)}")
        object.__setattr__(self, "dist_ths", tuple(float(t) for t in self.dist_ths))
        if float(self.dist_th_tp) not in self.dist_ths:
            raise ConfigError(
                f"dist_th_tp={self.dist_th_tp} is not one of dist_ths={self.dist_ths}",
                where=where,
                fix="add dist_th_tp to dist_ths",
            )
        if not 0.0 <= self.min_recall <= 1.0 or not 0.0 <= self.min_precision < 1.0:
            raise ConfigError(
                f"need 0 <= min_recall <= 1 and 0 <= min_precision < 1, got {self.min_recall}, {self.min_precision}",
                where=where,
                fix="use the official 0.1 / 0.1",
            )

    @classmethod
    def cvpr_2019(cls) -> "DetectionConfig":
        """The official ``detection_cvpr_2019`` configuration."""
        return cls()

    def serialize(self) -> dict:
        """JSON-friendly dict with the devkit's keys."""
        return {
            "class_range": dict(self.class_range),
            "dist_fcn": self.dist_fcn,
            "dist_ths": list(self.dist_ths),
            "dist_th_tp": self.dist_th_tp,
            "min_recall": self.min_recall,
            "min_precision": self.min_precision,
            "max_boxes_per_sample": self.max_boxes_per_sample,
            "mean_ap_weight": self.mean_ap_weight,
        }
