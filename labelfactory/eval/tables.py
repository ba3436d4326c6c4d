"""Markdown tables of :class:`~labelfactory.eval.nuscenes.DetectionMetrics`.

* :func:`per_class_table`: one row per class (AP, AP per threshold, the five TP errors, seen /
  unseen marker) plus a mean row, like the devkit's printed per-class summary.
* :func:`summary_table`: mAP, NDS, the five mean TP errors and, with a split, AP_seen /
  AP_unseen.
* :func:`comparison_table`: methods as rows, mAP / NDS / AP_seen / AP_unseen then per-class AP
  (unseen classes marked ``*``), the layout of the open-world 3D detection papers' Table 1.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

from labelfactory.classes import Split
from labelfactory.eval.constants import TP_METRIC_NAMES, TP_METRICS
from labelfactory.eval.nuscenes import DetectionMetrics

_SHORT_CLASS = {
    "car": "Car",
    "truck": "Truck",
    "bus": "Bus",
    "trailer": "Trailer",
    "construction_vehicle": "C.V.",
    "pedestrian": "Ped.",
    "motorcycle": "Motor.",
    "bicycle": "Bicycle",
    "traffic_cone": "T.C.",
    "barrier": "Barrier",
}
_TP_HEADER = {"trans_err": "ATE", "scale_err": "ASE", "orient_err": "AOE", "vel_err": "AVE", "attr_err": "AAE"}


def _fmt(value: float, scale: float = 1.0, digits: int = 3) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value * scale:.{digits}f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A Markdown table: first column left-aligned, the rest right-aligned; a ``|`` inside a cell
    is escaped (``\\|``), so a cell such as ``|dl| m`` stays one cell."""

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"

    out = [line(header), "|" + "|".join("---" if i == 0 else "---:" for i in range(len(header))) + "|"]
    return "\n".join(out + [line(r) for r in rows])


def _role(split: Split | None, name: str) -> str:
    if split is None:
        return ""
    return split.group(name) or ""


def per_class_table(metrics: DetectionMetrics, split: Split | None = None, digits: int = 3) -> str:
    """Per-class AP (mean and per threshold) and TP errors; NaN (excluded) errors print ``n/a``."""
    ths = list(metrics.config.dist_ths)
    header = ["Class", *(["Split"] if split else []), "AP", *[f"AP@{t:g}" for t in ths],
              *[_TP_HEADER[m] for m in TP_METRICS]]
    aps = metrics.mean_dist_aps
    rows = []
    for c in metrics.classes:
        rows.append([c, *([_role(split, c)] if split else []), _fmt(aps[c], digits=digits),
                     *[_fmt(metrics.label_aps[c][t], digits=digits) for t in ths],
                     *[_fmt(metrics.label_tp_errors[c][m], digits=digits) for m in TP_METRICS]])
    mean_row = ["**mean**", *([""] if split else []), _fmt(metrics.mean_ap, digits=digits), *[""] * len(ths),
                *[_fmt(metrics.tp_errors[m], digits=digits) for m in TP_METRICS]]
    return markdown_table(header, [*rows, mean_row])


def summary_table(metrics: DetectionMetrics, split: Split | None = None, digits: int = 3) -> str:
    """One row: mAP, NDS, mATE .. mAAE (+ AP_seen, AP_unseen with ``split``)."""
    header = ["mAP", "NDS", *[TP_METRIC_NAMES[m] for m in TP_METRICS]]
    row = [_fmt(metrics.mean_ap, digits=digits), _fmt(metrics.nd_score, digits=digits),
           *[_fmt(metrics.tp_errors[m], digits=digits) for m in TP_METRICS]]
    if split is not None:
        header += ["AP_seen", "AP_unseen"]
        row += [_fmt(metrics.ap_seen(split), digits=digits), _fmt(metrics.ap_unseen(split), digits=digits)]
    return markdown_table(header, [row])


def comparison_table(results: Mapping[str, DetectionMetrics], split: Split | None = None, percent: bool = True) -> str:
    """Methods x (mAP, NDS, AP_seen, AP_unseen, per-class AP); unseen class columns end in ``*``.

    ``percent``: print values x100 with one decimal (the papers' style), else 3 decimals.
    """
    if not results:
        raise ValueError("comparison_table needs at least one result")
    scale, digits = (100.0, 1) if percent else (1.0, 3)
    classes = next(iter(results.values())).classes
    header = ["Method", "mAP", "NDS", *(["AP_seen", "AP_unseen"] if split else []),
              *[_SHORT_CLASS[c] + ("*" if split and c in split.unseen else "") for c in classes]]
    rows = []
    for method, m in results.items():
        aps = m.mean_dist_aps
        rows.append([method, _fmt(m.mean_ap, scale, digits), _fmt(m.nd_score, scale, digits),
                     *([_fmt(m.ap_seen(split), scale, digits), _fmt(m.ap_unseen(split), scale, digits)] if split else []),
                     *[_fmt(aps.get(c, math.nan), scale, digits) for c in classes]])
    return markdown_table(header, rows)
