"""Constants and configuration of the nuScenes detection metric (nuscenes-devkit 1.2.0).

Everything here mirrors ``nuscenes/eval/detection/{constants.py, configs/detection_cvpr_2019.json}``;
see ``/work/shared/reference/algorithms.md`` section 4 for the semantics.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

from labelfactory.classes import CLASSES
from labelfactory.errors import ConfigError

#: The 8 nuScenes attribute names a box may carry ('' means "no attribute").
ATTRIBUTE_NAMES: tuple[str, ...] = (
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "cycle.with_rider",
    "cycle.without_rider",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
)

#: True-positive metrics, in the devkit's order.
TP_METRICS: tuple[str, ...] = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")

#: Printed names of the mean TP errors.
TP_METRIC_NAMES: dict[str, str] = {
    "trans_err": "mATE",
    "scale_err": "mASE",
    "orient_err": "mAOE",
    "vel_err": "mAVE",
    "attr_err": "mAAE",
}

#: TP metrics the devkit sets to NaN (excluded from the class means) per class.
TP_EXCLUSIONS: Mapping[str, frozenset[str]] = MappingProxyType(
    {
        "traffic_cone": frozenset({"attr_err", "vel_err", "orient_err"}),
        "barrier": frozenset({"attr_err", "vel_err"}),
    }
)

#: ``detection_cvpr_2019`` evaluation ranges in metres (xy distance to the ego vehicle).
CVPR_2019_CLASS_RANGE: Mapping[str, float] = MappingProxyType(
    {
        "car": 50.0,
        "truck": 50.0,
        "bus": 50.0,
        "trailer": 50.0,
        "construction_vehicle": 50.0,
        "pedestrian": 40.0,
        "motorcycle": 40.0,
        "bicycle": 40.0,
        "traffic_cone": 30.0,
        "barrier": 30.0,
    }
)

#: Number of recall sample points of the interpolated curves (0, 0.01, ..., 1).
RECALL_POINTS = 101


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
        from labelfactory.eval.matching import DISTANCE_FUNCTIONS  # late: matching imports this module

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
