"""What a frozen :class:`~labelfactory.models.teacher.BEVTeacher` says about a batch, as boxes.

One eval-mode forward pass on the teacher's device (the batch is moved there once) decoded on the host (float64 boxes in the lidar frame,
:mod:`labelfactory.geometry.boxes`):

* :func:`predict`: per frame the refined local boxes, the global detections and the heatmap
  proposals (:class:`TeacherPrediction`); :func:`refine` / :func:`detect` take one of them;
* :func:`out_of_fold`: the transfer probes' predictions for matched seen-class proposals, which
  the teacher stage calibrates the transfer to unseen classes on (:mod:`labelfactory.models.transfer`).

Local boxes are corrected as the teacher's calibration says: seen classes by the local stream's own
correction, unseen classes (with transfer probes) by the return cover and then the probes'
ensemble, shrunk as far as it was validated; a class without a heading keeps its GBS yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from labelfactory.models.batch import Batch, LocalQueries
from labelfactory.models.box_coder import apply_correction, decode_center, long_side_first
from labelfactory.models.cover import return_extremes
from labelfactory.models.detections import Detections, RefinedBoxes
from labelfactory.models.hpd import HeatmapProposals, extract_proposals
from labelfactory.models.inference import eval_forward, model_device
from labelfactory.models.teacher import BEVTeacher, GlobalOutput, LocalOutput, matched_targets, query_frames, targets_long_side_first
from labelfactory.models.transfer import COVER_REACHES, OutOfFold, TransferCalibration, ensemble, scale_correction


@dataclass
class TeacherPrediction:
    """Everything the frozen teacher says about one frame (one forward pass)."""

    refined: RefinedBoxes | None
    detections: Detections
    proposals: HeatmapProposals


@torch.no_grad()
def predict(
    teacher: BEVTeacher, batch: Batch, num_proposals: int | None = None, score_threshold: float | None = None
) -> list[TeacherPrediction]:
    """One frozen forward pass: per frame, the refined local boxes (None without local queries), the
    global detections (score = sigmoid(class logit) x heatmap peak score, at the query's class,
    kept when >= ``score_threshold``) and the top-``num_proposals`` heatmap proposals for HPD."""
    cfg = teacher.cfg
    batch = batch.to(model_device(teacher))
    out = eval_forward(teacher, batch)
    thr = cfg.score_threshold if score_threshold is None else score_threshold
    k = cfg.num_queries if num_proposals is None else num_proposals
    proposals = extract_proposals(torch.sigmoid(out.heatmap_logits), teacher.grid, k, cfg.peak_kernel)
    detections = global_detections(teacher, out.global_, thr)
    refined = refined_boxes(teacher, out.local, batch)
    return [TeacherPrediction(refined[b], detections[b], proposals[b].detach()) for b in range(len(batch))]


def refine(teacher: BEVTeacher, batch: Batch) -> list[RefinedBoxes | None]:
    """Locally refined GBS boxes of every frame (row-aligned with ``batch.local``)."""
    return [p.refined for p in predict(teacher, batch)]


def detect(teacher: BEVTeacher, batch: Batch, score_threshold: float | None = None) -> list[Detections]:
    """Global top-K detections of every frame."""
    return [p.detections for p in predict(teacher, batch, score_threshold=score_threshold)]


@torch.no_grad()
def out_of_fold(teacher: BEVTeacher, batch: Batch) -> OutOfFold:
    """The transfer probes' predictions for the batch's matched seen-class proposals, each from
    the probe that never saw its GT class (empty without probes or matches)."""
    empty = OutOfFold.concat([])
    if teacher.transfer_probes is None:
        return empty
    batch = batch.to(model_device(teacher))
    out = eval_forward(teacher, batch).local
    if out is None:
        return empty
    frames = query_frames(batch)
    matched, labels = matched_targets(out, frames)
    held = teacher.transfer_probes.held_out_index
    r = torch.nonzero(matched & torch.isin(labels, held)).squeeze(1)
    if r.numel() == 0:
        return empty
    j = (labels[r, None] == held[None, :]).to(torch.int64).argmax(dim=1)  # the probe that held it out
    rows = r.cpu().numpy()
    targets = targets_long_side_first(frames, teacher.footprint_only).cpu().numpy()[rows]
    boxes = stream_boxes(teacher, out, batch, None)[rows]
    extremes = return_extremes(batch.points, batch.point_batch, torch.from_numpy(boxes), out.batch_index[r], COVER_REACHES)
    return OutOfFold(labels[r].cpu().numpy().astype(np.int64), boxes, targets.astype(np.float64),
                     out.probe_correction[j, r].double().cpu().numpy(),
                     torch.sigmoid(out.probe_flip_logit[j, r]).double().cpu().numpy(), extremes)


def global_detections(teacher: BEVTeacher, out: GlobalOutput, threshold: float) -> list[Detections]:
    """Per frame, the global queries scoring ``>= threshold``, best first."""
    boxes = decode_center(out.box_code, out.peaks.cell_centers(), teacher.grid).double().cpu().numpy()
    probs = torch.sigmoid(out.logits)
    labels = out.peaks.labels
    scores = (probs.gather(2, labels[..., None]).squeeze(2) * out.peaks.scores).cpu().numpy()
    probs, labels = probs.cpu().numpy(), labels.cpu().numpy()
    result = []
    for b in range(boxes.shape[0]):
        keep = scores[b] >= threshold
        order = np.argsort(-scores[b][keep], kind="stable")
        idx = np.flatnonzero(keep)[order]
        result.append(Detections(boxes[b][idx], scores[b][idx].astype(np.float32), labels[b][idx].astype(np.int64),
                                 probs[b][idx].astype(np.float32), np.full((idx.size, 2), np.nan)))
    return result


def refined_boxes(teacher: BEVTeacher, out: LocalOutput | None, batch: Batch) -> list[RefinedBoxes | None]:
    """Per frame, its local queries' boxes corrected (module doc); queries off the grid keep their box
    with zero class probabilities and ``in_range`` False."""
    cfg = teacher.cfg
    result: list[RefinedBoxes | None] = [None if q is None else _unrefined(q, cfg.num_classes) for q in batch.local]
    if out is None:
        return result
    probs = torch.sigmoid(out.logits).cpu().numpy().astype(np.float32)
    corr = out.correction.double().cpu().numpy()
    p_flip = torch.sigmoid(out.flip_logit).double().cpu().numpy()
    if out.probe_correction is not None:  # unseen classes: the probes' (validated) correction
        probe_corr, probe_flip = ensemble(out.probe_correction.double().cpu().numpy(),
                                          torch.sigmoid(out.probe_flip_logit).double().cpu().numpy())
    has = out.has_cells.cpu().numpy()
    bidx = out.batch_index.cpu().numpy()
    swapped = out.swapped.cpu().numpy()
    unseen_mask, yaw_defined, flip_defined = (m.cpu().numpy() for m in (teacher.unseen_mask, teacher.yaw_defined,
                                                                         teacher.flip_defined))
    cal = teacher.transfer_calibration if teacher.transfer_probes is not None else None
    boxes_seen = stream_boxes(teacher, out, batch, cal)
    for b, q in enumerate(batch.local):
        if q is None or len(q) == 0:
            continue
        rows = np.flatnonzero(bidx == b)
        c = corr[rows].copy()
        pf = p_flip[rows].copy()
        unseen = unseen_mask[q.labels]
        threshold = np.full(rows.size, cfg.flip_threshold)
        if cal is not None:  # unseen classes: the probes' correction, as far as it was validated
            c[unseen], pf[unseen] = probe_corr[rows][unseen], probe_flip[rows][unseen]
            c[unseen] = scale_correction(c[unseen], cal.center, cal.size, cal.yaw)
            threshold[unseen] = cal.flip_threshold
        c[~yaw_defined[q.labels], 6:8] = (0.0, 1.0)  # no heading: keep the GBS yaw
        f = (pf > threshold) & flip_defined[q.labels]
        fixed = long_side_first(apply_correction(boxes_seen[rows], c, f, cfg.max_log_scale), swapped[rows], inverse=True)
        boxes = np.where(has[rows, None], fixed, q.boxes)
        p = np.where(has[rows, None], probs[rows], 0.0).astype(np.float32)
        result[b] = RefinedBoxes(boxes, p[np.arange(rows.size), q.labels], q.labels.copy(), p, has[rows].copy())
    return result


def stream_boxes(teacher: BEVTeacher, out: LocalOutput, batch: Batch, cal: TransferCalibration | None) -> np.ndarray:
    """The local rows' query boxes (M, 7) float64 as the stream saw them (:func:`long_side_first`),
    the unseen-class rows on the grid moved to cover their returns as ``cal`` says."""
    frames = query_frames(batch)
    boxes = long_side_first(np.concatenate([q.boxes for q in frames]), out.swapped.cpu().numpy())
    if cal is None or (cal.cover_cap <= 0 and cal.top is None):
        return boxes
    unseen = teacher.unseen_mask.cpu().numpy()[np.concatenate([q.labels for q in frames])]
    rows = np.flatnonzero(unseen & out.has_cells.cpu().numpy())
    reaches = (cal.reach,) if cal.cover_cap > 0 else ()
    extremes = return_extremes(batch.points, batch.point_batch, torch.from_numpy(boxes[rows]),
                               out.batch_index[rows], reaches)
    boxes[rows] = cal.cover(boxes[rows], extremes)
    return boxes


def _unrefined(q: LocalQueries, num_classes: int) -> RefinedBoxes:
    m = len(q)
    return RefinedBoxes(q.boxes.copy(), np.zeros(m, np.float32), q.labels.copy(), np.zeros((m, num_classes), np.float32),
                        np.zeros(m, bool))
