"""The data model of a proposal-quality report, with a JSON round trip (NaN <-> null)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Mapping

import numpy as np


@dataclass
class ClassQuality:
    """Quality of one class. ``ap_center`` / ``ap_iou``: threshold (str, m or IoU) -> AP and
    ``ap`` their nuScenes mean over the centre thresholds; NaN where the class has no GT.
    Precision / recall / errors are at the 2 m centre threshold (``proposals.TP_DIST_TH``);
    errors are NaN without matches. ``size_abs_err`` is ``(|dl|, |dw|, |dh|)`` m, yaw errors rad."""

    name: str
    group: str
    num_gt: int
    num_proposals: int
    ap: float
    ap_center: dict[str, float]
    ap_iou: dict[str, float]
    precision: float
    recall: float
    num_tp: int
    trans_err: float
    scale_err: float
    size_abs_err: list[float]
    yaw_err: float
    yaw_err_pi: float


@dataclass
class GroupQuality:
    """Means over ``classes`` (the group's classes with GT) plus class-agnostic recall numbers.

    ``ar``: ``"100"``/``"1000"`` -> AR of this group's GT; ``ar_by_iou``: K -> recall per
    ``proposals.AR_IOU_THS``. ``recall_by_distance`` / ``gt_by_distance``: per
    ``proposals.DISTANCE_EDGES`` bin, recall at 2 m (NaN without GT) and the GT count.
    """

    name: str
    classes: list[str]
    num_gt: int
    num_proposals: int
    ap: float
    ap_center: dict[str, float]
    ap_iou: dict[str, float]
    precision: float
    recall: float
    trans_err: float
    scale_err: float
    size_abs_err: list[float]
    yaw_err: float
    yaw_err_pi: float
    ar: dict[str, float]
    ar_by_iou: dict[str, list[float]]
    recall_by_distance: list[float]
    gt_by_distance: list[int]


@dataclass
class ExampleFrame:
    """GT and (top-scoring) proposals of one frame, for the report's BEV."""

    frame_id: str
    gt_boxes: list[list[float]]
    gt_classes: list[str]
    boxes: list[list[float]]
    classes: list[str]
    sources: list[str]


@dataclass
class ProposalReport:
    """Everything :func:`proposal_report` computed; JSON-serialisable via :meth:`to_dict`."""

    split: dict[str, Any]
    detector: str
    num_frames: int
    num_gt: int
    num_proposals: int
    counts: dict[str, int]
    settings: dict[str, Any]
    classes: list[ClassQuality]
    groups: dict[str, GroupQuality]
    example: ExampleFrame | None = None
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types; NaN/inf become None."""
        return _json_safe(asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ProposalReport":
        """Inverse of :meth:`to_dict` (None floats come back as NaN)."""
        d = _nan_back(dict(d))
        d["classes"] = [ClassQuality(**c) for c in d["classes"]]
        d["groups"] = {k: GroupQuality(**g) for k, g in d["groups"].items()}
        d["example"] = ExampleFrame(**d["example"]) if d.get("example") else None
        return cls(**{f.name: d[f.name] for f in fields(cls) if f.name in d})

    def class_quality(self, name: str) -> ClassQuality:
        for c in self.classes:
            if c.name == name:
                return c
        raise KeyError(name)


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


_FLOAT_FIELDS = {
    "precision", "recall", "trans_err", "scale_err", "yaw_err", "yaw_err_pi", "ap", "size_abs_err",
    "ap_center", "ap_iou", "ar", "ar_by_iou", "recall_by_distance",
}


def _nan_back(obj: Any, key: str = "") -> Any:
    """Inverse of :func:`_json_safe` for the metric fields: None -> NaN."""
    if isinstance(obj, dict):
        return {k: _nan_back(v, k if k in _FLOAT_FIELDS else key) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_nan_back(v, key) for v in obj]
    if obj is None and key in _FLOAT_FIELDS:
        return math.nan
    return obj
