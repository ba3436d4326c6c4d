"""match: Hungarian matching of projected seen-class GT boxes to 2D detections, per camera.

For every camera, each seen-class GT box whose centre is in front of the camera is projected and
clipped to the image (its enclosing rectangle), and assigned to that camera's 2D detections with
``scipy.optimize.linear_sum_assignment`` on the cost ``1 - IoU`` for the same class and a forbidden
cost across classes; pairs under ``min_iou`` are dropped. The GBS proposal lifted from the matched
detection is carried along, so the teacher learns how GBS boxes deviate from GT.

Only seen classes are read: unseen-class GT never influences this stage (tests pin that).
This is a one-to-one *assignment*, unlike the greedy centre-distance matching of nuScenes
evaluation (``labelfactory.eval``).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from pydantic import Field
from scipy.optimize import linear_sum_assignment

from labelfactory.config import Section
from labelfactory.geometry.iou import iou_2d
from labelfactory.geometry.projection import box_to_image_rect, project_points
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import MATCHES

FORBIDDEN = 1e6  # cost of a cross-class pair: never chosen over a same-class pair


class MatchConfig(Section):
    """``min_iou``: drop assigned pairs whose 2D IoU is below it."""

    min_iou: float = Field(default=0.3, ge=0.0, le=1.0)


def assign(gt_rects: np.ndarray, gt_classes: np.ndarray, det_rects: np.ndarray, det_classes: np.ndarray,
           min_iou: float) -> list[tuple[int, int, float]]:
    """Class-aware Hungarian assignment of image rectangles.

    ``gt_rects`` (G, 4), ``det_rects`` (D, 4) as x1, y1, x2, y2 pixels; classes (G,), (D,).
    Returns (gt index, det index, IoU) triples with IoU >= ``min_iou``, sorted by gt index.
    """
    if len(gt_rects) == 0 or len(det_rects) == 0:
        return []
    iou = iou_2d(gt_rects, det_rects)
    same = np.asarray(gt_classes)[:, None] == np.asarray(det_classes)[None, :]
    cost = np.where(same, 1.0 - iou, FORBIDDEN)
    rows, cols = linear_sum_assignment(cost)
    keep = same[rows, cols] & (iou[rows, cols] >= min_iou) & (iou[rows, cols] > 0)
    return sorted((int(r), int(c), float(iou[r, c])) for r, c in zip(rows[keep], cols[keep]))


def run_frame(ctx: FrameContext[MatchConfig]) -> pa.Table:
    cfg, split = ctx.section, ctx.split
    frame = ctx.frame
    gt = frame.gt.select(split.seen_mask(frame.gt.classes))  # unseen GT is dropped before anything else reads it
    dets = ctx.inputs["detect2d"].to_pydict()
    props = ctx.inputs["gbs"].to_pydict()
    proposal_of = {d: p for d, p in zip(props["det_id"], props["proposal_id"])}
    rows = []
    for cam in frame.cameras:
        idx = [i for i, c in enumerate(dets["camera"]) if c == cam.name and split.is_seen(dets["class_name"][i])]
        if not idx or not len(gt):
            continue
        _, depth = project_points(gt.boxes[:, :3], cam.K, cam.lidar2cam)
        front = depth > 0.1
        rects, valid = box_to_image_rect(gt.boxes, cam.K, cam.lidar2cam, cam.width, cam.height)
        gsel = np.flatnonzero(front & valid)
        if not len(gsel):
            continue
        det_rects = np.array([[dets[k][i] for k in ("x1", "y1", "x2", "y2")] for i in idx], dtype=np.float64)
        det_classes = np.array([dets["class_name"][i] for i in idx], dtype=object)
        for g, d, iou in assign(rects[gsel], gt.classes[gsel], det_rects, det_classes, cfg.min_iou):
            det_id = dets["det_id"][idx[d]]
            rows.append({"frame_id": frame.frame_id, "gt_id": str(gt.ids[gsel[g]]), "det_id": det_id,
                         "proposal_id": proposal_of.get(det_id, ""), "camera": cam.name,
                         "class_name": str(gt.classes[gsel[g]]), "iou": iou})
    return pa.Table.from_pylist(rows, schema=MATCHES)


STAGE = Stage(name="match", version="1", kind="map", config_type=MatchConfig, inputs=("ingest", "detect2d", "gbs"),
              schema=MATCHES, run_frame=run_frame,
              description="Hungarian matching of seen-class GT to 2D detections / GBS proposals")
