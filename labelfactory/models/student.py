"""LiDAR-only CenterPoint-style student.

Dynamic PointPillars features scattered to the BEV grid, a BEV U-Net backbone and a CenterPoint head:
per-class centre heatmaps (Gaussian targets, focal loss) and a dense regression of
:data:`~labelfactory.models.heatmap.CENTER_CODE` (centre offset in cells, z, log size, sin/cos yaw),
plus velocity when ``with_velocity`` (supervised only where the label has one). Trained on the label
pool; unseen-class heatmap channels are weighted by ``unseen_cls_weight``; optional Heatmap Proposal
Distillation from the teacher's proposals (``cfg.hpd``). Decoding: top-K peaks (3x3 max-pool), score
threshold, class-aware rotated-BEV NMS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from labelfactory.geometry.nms import class_aware_nms
from labelfactory.models.batch import Batch
from labelfactory.models.config import StudentConfig
from labelfactory.models.detections import Detections
from labelfactory.models.encoders import BEVUNet, PillarEncoder, conv_block
from labelfactory.models.heatmap import (
    CENTER_CODE,
    PRIOR_BIAS,
    VELOCITY_CODE,
    build_center_targets,
    gather_cells,
    heatmap_focal_loss,
    topk_peaks,
)
from labelfactory.models.hpd import HeatmapProposals, extract_proposals, hpd_loss
from labelfactory.models.inference import eval_forward
from labelfactory.models.losses import masked_l1


@dataclass
class StudentOutput:
    heatmap_logits: torch.Tensor  # (B, C, H, W)
    box_code: torch.Tensor  # (B, D, H, W), D = 8 (+2 with velocity)


class CenterPointStudent(nn.Module):
    """The student. ``forward(batch) -> StudentOutput``; ``training_loss(batch, step)``; ``detect(batch)``."""

    kind = "student"

    def __init__(self, cfg: StudentConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.grid
        C, hc = cfg.num_classes, cfg.head_channels
        self.code_names = CENTER_CODE + (VELOCITY_CODE if cfg.with_velocity else ())
        self.pillars = PillarEncoder(cfg.grid, cfg.pillar_channels)
        self.backbone = BEVUNet(cfg.pillar_channels, cfg.backbone_channels, hc, cfg.backbone_levels, cfg.backbone_blocks)
        self.heatmap_head = nn.Sequential(conv_block(hc, hc), nn.Conv2d(hc, C, 1))
        nn.init.constant_(self.heatmap_head[-1].bias, PRIOR_BIAS)
        self.box_head = nn.Sequential(conv_block(hc, hc), nn.Conv2d(hc, len(self.code_names), 1))
        code_weight = [1.0] * len(CENTER_CODE) + [cfg.velocity_code_weight] * (len(self.code_names) - len(CENTER_CODE))
        self.register_buffer("code_weight", torch.tensor(code_weight), persistent=False)
        self.register_buffer("class_weight", torch.tensor(cfg.class_weights()), persistent=False)

    def forward(self, batch: Batch) -> StudentOutput:
        if batch.points is None:
            raise ValueError("the student needs LiDAR points; build samples with InputSpec.for_student(cfg)")
        bev = self.pillars(batch.points, batch.point_batch, len(batch))
        x = self.backbone(bev)
        return StudentOutput(self.heatmap_head(x), self.box_head(x))

    # ------------------------------------------------------------------ training

    def training_loss(self, batch: Batch, step: int = 0) -> tuple[torch.Tensor, dict[str, float]]:
        """Heatmap focal + 0.25 x masked L1 regression (+ HPD when ``cfg.hpd.active(step)``)."""
        cfg = self.cfg
        out = self(batch)
        C = cfg.num_classes
        targets = [
            build_center_targets(b, l, self.grid, C, velocity=v, with_velocity=cfg.with_velocity,
                                 min_overlap=cfg.gaussian_overlap, min_radius=cfg.min_radius)
            for b, l, v in zip(batch.boxes, batch.labels, batch.velocity)
        ]
        hm_loss = heatmap_focal_loss(out.heatmap_logits, torch.stack([t.heatmap for t in targets]), self.class_weight)
        D = out.box_code.shape[1]
        pred = torch.cat([out.box_code[b].reshape(D, -1)[:, t.ind].T for b, t in enumerate(targets)])
        code_t = torch.cat([t.box_code for t in targets])
        mask = torch.cat([t.code_mask for t in targets])
        reg_loss = masked_l1(pred, code_t, mask, self.code_weight) / (code_t.shape[0] + 1e-4)
        total = cfg.heatmap_weight * hm_loss + cfg.reg_weight * reg_loss
        parts = {"heatmap": float(hm_loss.detach()), "reg": float(reg_loss.detach())}
        if cfg.hpd.active(step) and batch.teacher_proposals is not None:
            hpd = cfg.hpd
            student_props = extract_proposals(torch.sigmoid(out.heatmap_logits), self.grid, hpd.k, hpd.peak_kernel)
            loss, matches = hpd_loss(batch.teacher_proposals, student_props, hpd.radius, hpd.lambda_prior, hpd.lambda_score)
            total = total + hpd.weight * loss
            parts.update(hpd=float(loss.detach()), hpd_matches=float(matches))
        return total, parts

    # ------------------------------------------------------------------ inference

    def decode(self, out: StudentOutput, score_threshold: float | None = None) -> list[Detections]:
        """Peaks -> boxes, then class-aware rotated BEV NMS, at most ``max_detections`` per frame."""
        cfg = self.cfg
        thr = cfg.score_threshold if score_threshold is None else score_threshold
        probs = torch.sigmoid(out.heatmap_logits)
        peaks = topk_peaks(probs, cfg.pre_max, cfg.peak_kernel)
        code = gather_cells(out.box_code, peaks.iy, peaks.ix).double()  # (B, K, D)
        class_probs = gather_cells(probs, peaks.iy, peaks.ix).float().numpy()
        cells = torch.stack([peaks.ix, peaks.iy], dim=-1).double() + code[..., :2]
        centre = self.grid.cell_to_world(cells)
        dims = torch.exp(code[..., 3:6].clamp(-6.0, 6.0))
        yaw = torch.atan2(code[..., 6], code[..., 7])
        boxes = torch.cat([centre, code[..., 2:3], dims, yaw[..., None]], dim=-1).numpy()
        vel = code[..., 8:10].numpy() if cfg.with_velocity else np.full(boxes.shape[:2] + (2,), np.nan)
        scores = peaks.scores.float().numpy()
        labels = peaks.labels.numpy().astype(np.int64)
        result = []
        for b in range(boxes.shape[0]):
            idx = np.flatnonzero(scores[b] >= thr)
            if idx.size:
                kept = class_aware_nms(boxes[b][idx], scores[b][idx], labels[b][idx], cfg.nms_iou)
                idx = idx[kept[: cfg.max_detections]]
            result.append(Detections(boxes[b][idx], scores[b][idx], labels[b][idx], class_probs[b][idx], vel[b][idx]))
        return result

    def detect(self, batch: Batch, score_threshold: float | None = None) -> list[Detections]:
        """Detections of every frame (boxes, scores, labels, class probabilities, velocity or NaN)."""
        return self.decode(eval_forward(self, batch), score_threshold)

    def heatmap_proposals(self, batch: Batch, k: int | None = None) -> list[HeatmapProposals]:
        """Top-``k`` heatmap proposals of every frame (e.g. to inspect HPD)."""
        out = eval_forward(self, batch)
        return [p.detach() for p in extract_proposals(torch.sigmoid(out.heatmap_logits), self.grid, k or self.cfg.hpd.k,
                                                      self.cfg.hpd.peak_kernel)]
