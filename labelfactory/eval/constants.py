"""Constants of the nuScenes detection metric (nuscenes-devkit 1.2.0).

Mirrors ``nuscenes/eval/detection/constants.py`` and the class ranges of
``configs/detection_cvpr_2019.json``; the metric's settings are
:class:`~labelfactory.eval.config.DetectionConfig`.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Mapping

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
