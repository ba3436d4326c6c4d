"""What the track changes, measured: per-class errors of boxes matched to GT (devkit semantics).

For one set of boxes (``labels`` or ``proposals`` rows) on the given frames, per class: the devkit's
greedy centre-distance matching at 2 m (:func:`labelfactory.eval.matching.match`, GT without
LiDAR points and boxes beyond the class range dropped, as ``report pool`` does), then for the
true positives (:func:`labelfactory.eval.nuscenes.tp_errors`): ``scale_err`` (1 - aligned IoU),
``vel_err`` (AVE: L2 of the velocity difference, m/s, over TPs with a known velocity),
``heading_reversal`` (share of TPs whose heading is more than a quarter turn from the GT's; only
for classes with a full-turn heading) and the same two restricted to *moving* GT (speed above
:data:`MOVING_SPEED`), and ``velocity_known`` (share of moving TPs that carry a velocity).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.classes import HALF_TURN_SYMMETRIC, HEADINGLESS
from labelfactory.eval.boxes import EvalBoxes
from labelfactory.eval.filter import class_range_mask
from labelfactory.eval.matching import match
from labelfactory.eval.nuscenes import angle_diff, mean_error, tp_errors
from labelfactory.schemas.codecs import box_array

MOVING_SPEED = 1.0  # m/s: the "moving object"
MATCH_DISTANCE = 2.0  # m


def _eval(tbl: pa.Table, source: str) -> EvalBoxes | None:
    if tbl.num_rows == 0:
        return None
    vel = (np.stack([tbl[c].to_numpy(zero_copy_only=False).astype(np.float64) for c in ("vx", "vy")], axis=1)
           if "vx" in tbl.column_names else None)
    score = tbl["score"].to_numpy(zero_copy_only=False).astype(np.float64) if "score" in tbl.column_names else None
    pts = tbl["num_points"].to_numpy(zero_copy_only=False).astype(np.int64) if "num_points" in tbl.column_names else None
    return EvalBoxes.from_boxes(np.array(tbl["frame_id"].to_pylist(), dtype=object),
                                np.array(tbl["class_name"].to_pylist(), dtype=object), box_array(tbl),
                                score=score, velocity=vel, num_pts=pts, source=source)


def class_errors(gt: pa.Table, boxes: pa.Table, classes: list[str], frames: list[str],
                 class_range: dict[str, float]) -> dict[str, dict]:
    """Per class of ``classes`` with GT: ``{matches, scale_err, heading_reversal, moving,
    heading_reversal_moving, vel_err_moving, velocity_known}`` (None where undefined), see the
    module doc. ``gt``: GT rows (``data.rows.gt_table``, with ``vx, vy, num_points``)."""
    wanted = pa.array(frames)
    g = gt.filter(pc.and_(pc.is_in(gt["frame_id"], wanted), pc.greater(gt["num_points"], 0)))
    p = boxes.filter(pc.is_in(boxes["frame_id"], wanted))
    out: dict[str, dict] = {}
    for c in classes:
        gc = g.filter(pc.equal(g["class_name"], c))
        pcls = p.filter(pc.equal(p["class_name"], c))
        ge = _eval(gc, "gt")
        if ge is None:
            continue
        ge = ge.select(class_range_mask(ge, class_range))
        pe = _eval(pcls, "boxes")
        if pe is not None:
            pe = pe.select(class_range_mask(pe, class_range))
        if not len(ge):
            continue
        if pe is None or not len(pe):
            out[c] = {"matches": 0}
            continue
        m = match(ge, pe, c, [MATCH_DISTANCE], sample_order=frames)
        tp = m.gt_rows[0] >= 0
        g_rows, p_rows = m.gt_rows[0][tp], m.pred_rows[tp]
        out[c] = _errors(ge, g_rows, pe, p_rows, c)
    return out


def _errors(ge: EvalBoxes, g_rows: np.ndarray, pe: EvalBoxes, p_rows: np.ndarray, c: str) -> dict:
    err = tp_errors(ge, g_rows, pe, p_rows, c)
    speed = np.hypot(ge.velocity[g_rows, 0], ge.velocity[g_rows, 1])
    moving = speed > MOVING_SPEED
    headed = c not in HEADINGLESS and c not in HALF_TURN_SYMMETRIC
    reversed_ = np.abs(angle_diff(ge.yaw[g_rows], pe.yaw[p_rows], 2 * np.pi)) > np.pi / 2
    known = np.isfinite(err["vel_err"])

    def share(mask: np.ndarray) -> float | None:
        return float(reversed_[mask].mean()) if headed and mask.any() else None

    return {
        "matches": int(len(g_rows)),
        "scale_err": mean_error(err["scale_err"]),
        "heading_reversal": share(np.ones(len(g_rows), dtype=bool)),
        "moving": int(moving.sum()),
        "heading_reversal_moving": share(moving),
        "vel_err_moving": mean_error(err["vel_err"][moving]) if moving.any() else None,
        "velocity_known": float(known[moving].mean()) if moving.any() else None,
        "moving_known": int((known & moving).sum()),
    }


def pooled(per_class: dict[str, dict]) -> dict:
    """Over all classes: match-weighted heading reversal (all / moving) and velocity error of moving
    TPs, and the class mean of the scale error (as the devkit's TP metrics)."""
    def weighted(key: str, count: str) -> float | None:
        pairs = [(v[key], v[count] if count != "matches" else v["matches"]) for v in per_class.values()
                 if v.get(key) is not None and v.get(count, 0)]
        total = sum(n for _, n in pairs)
        return sum(x * n for x, n in pairs) / total if total else None

    scales = [v["scale_err"] for v in per_class.values() if v.get("scale_err") is not None]
    return {"matches": sum(v.get("matches", 0) for v in per_class.values()),
            "scale_err": float(np.mean(scales)) if scales else None,
            "heading_reversal": weighted("heading_reversal", "matches"),
            "heading_reversal_moving": weighted("heading_reversal_moving", "moving"),
            "vel_err_moving": weighted("vel_err_moving", "moving_known"),
            "velocity_known": weighted("velocity_known", "moving")}


def _cell(v) -> str:
    return "n/a" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)


def markdown_lines(columns: dict[str, dict]) -> list[str]:
    """The report's error tables: per column the pooled errors, then per class ``fused -> pool``
    (when both columns exist). ``columns``: name -> ``{"unseen": pooled(...), "per_class": ...}``."""
    keys = ("matches", "heading_reversal", "heading_reversal_moving", "scale_err", "vel_err_moving", "velocity_known")
    lines = ["", f"Matched unseen boxes ({MATCH_DISTANCE:g} m, devkit matching): heading reversal (all / moving GT, "
             f"speed > {MOVING_SPEED:g} m/s), scale error, velocity error of moving GT (AVE, m/s) and the share of "
             "those carrying a velocity:", "",
             "| source | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    lines += ["| " + name + " | " + " | ".join(_cell(col["unseen"].get(k)) for k in keys) + " |"
              for name, col in columns.items()]
    if "fused" in columns and "pool" in columns:
        before, after = columns["fused"]["per_class"], columns["pool"]["per_class"]
        lines += ["", "Per class, fused -> pool:", "", "| class | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
        for c in sorted(set(before) | set(after)):
            b, a = before.get(c, {}), after.get(c, {})
            lines.append(f"| {c} | " + " | ".join(f"{_cell(b.get(k))} -> {_cell(a.get(k))}" for k in keys) + " |")
    return lines
