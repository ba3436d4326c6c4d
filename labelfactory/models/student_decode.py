"""What a trained :class:`~labelfactory.models.student.CenterPointStudent` detects, as boxes.

:func:`decode`: the top ``pre_max`` heatmap peaks (3x3 max-pool), their
:data:`~labelfactory.models.box_coder.CENTER_CODE` decoded in float64 at the peak's integer cell,
scores ``>= score_threshold``, class-aware rotated-BEV NMS at ``nms_iou``, at most
``max_detections`` per frame. :func:`detect` runs the eval-mode forward pass first (on the
student's device, the batch moved there once; boxes come back as host arrays);
:func:`heatmap_proposals` gives the heatmap's top-k proposals (as HPD sees them).
"""

from __future__ import annotations

import numpy as np
import torch

from labelfactory.geometry.nms import class_aware_nms
from labelfactory.models.batch import Batch
from labelfactory.models.box_coder import decode_center
from labelfactory.models.detections import Detections
from labelfactory.models.heatmap import gather_cells, topk_peaks
from labelfactory.models.hpd import HeatmapProposals, extract_proposals
from labelfactory.models.inference import eval_forward, model_device
from labelfactory.models.student import CenterPointStudent, StudentOutput


def decode(student: CenterPointStudent, out: StudentOutput, score_threshold: float | None = None) -> list[Detections]:
    """Per frame: peaks -> boxes, then class-aware rotated BEV NMS, at most ``max_detections``."""
    cfg = student.cfg
    thr = cfg.score_threshold if score_threshold is None else score_threshold
    probs = torch.sigmoid(out.heatmap_logits)
    peaks = topk_peaks(probs, cfg.pre_max, cfg.peak_kernel)
    code = gather_cells(out.box_code, peaks.iy, peaks.ix).double()  # (B, K, D)
    class_probs = gather_cells(probs, peaks.iy, peaks.ix).float().cpu().numpy()
    cells = torch.stack([peaks.ix, peaks.iy], dim=-1).double()
    boxes = decode_center(code, cells, student.grid).cpu().numpy()
    vel = code[..., 8:10].cpu().numpy() if cfg.with_velocity else np.full(boxes.shape[:2] + (2,), np.nan)
    scores = peaks.scores.float().cpu().numpy()
    labels = peaks.labels.cpu().numpy().astype(np.int64)
    result = []
    for b in range(boxes.shape[0]):
        idx = np.flatnonzero(scores[b] >= thr)
        if idx.size:
            kept = class_aware_nms(boxes[b][idx], scores[b][idx], labels[b][idx], cfg.nms_iou)
            idx = idx[kept[: cfg.max_detections]]
        result.append(Detections(boxes[b][idx], scores[b][idx], labels[b][idx], class_probs[b][idx], vel[b][idx]))
    return result


def detect(student: CenterPointStudent, batch: Batch, score_threshold: float | None = None) -> list[Detections]:
    """Detections of every frame (boxes, scores, labels, class probabilities, velocity or NaN)."""
    return decode(student, eval_forward(student, batch.to(model_device(student))), score_threshold)


def heatmap_proposals(student: CenterPointStudent, batch: Batch, k: int | None = None) -> list[HeatmapProposals]:
    """Top-``k`` (default ``hpd.k``) heatmap proposals of every frame (e.g. to inspect HPD)."""
    hpd = student.cfg.hpd
    out = eval_forward(student, batch.to(model_device(student)))
    return [p.detach() for p in extract_proposals(torch.sigmoid(out.heatmap_logits), student.grid, k or hpd.k, hpd.peak_kernel)]
