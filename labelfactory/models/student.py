"""LiDAR-only CenterPoint-style student.

Dynamic PointPillars features scattered to the BEV grid (with ``time_lag`` each point also carries
its time lag, so that a mover's multi-sweep smear tells its velocity, as in CenterPoint), a BEV
U-Net backbone and a CenterPoint head:
per-class centre heatmaps (Gaussian targets, focal loss) and a dense regression of
:data:`~labelfactory.models.box_coder.CENTER_CODE` (centre offset in cells, z, log size, sin/cos yaw),
plus velocity when ``with_velocity`` (supervised only where the label has one). Trained on the label
pool; unseen-class heatmap channels are weighted by ``unseen_cls_weight``; optional Heatmap Proposal
Distillation from the teacher's proposals (``cfg.hpd``). Decoding: top-K peaks (3x3 max-pool), score
threshold, class-aware rotated-BEV NMS (:mod:`labelfactory.models.student_decode`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from labelfactory.models.batch import Batch
from labelfactory.models.box_coder import CENTER_CODE
from labelfactory.models.config import StudentConfig
from labelfactory.models.encoders import POINT_FEATURES, BEVUNet, PillarEncoder, conv_block
from labelfactory.models.heatmap import PRIOR_BIAS, VELOCITY_CODE, build_center_targets, heatmap_focal_loss
from labelfactory.models.hpd import extract_proposals, hpd_loss
from labelfactory.models.losses import LossResult, masked_l1


@dataclass
class StudentOutput:
    heatmap_logits: torch.Tensor  # (B, C, H, W)
    box_code: torch.Tensor  # (B, D, H, W), D = 8 (+2 with velocity)


class CenterPointStudent(nn.Module):
    """The student: ``forward(batch) -> StudentOutput``, ``training_loss(batch, step) -> LossResult``."""

    kind = "student"

    def __init__(self, cfg: StudentConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.grid
        C, hc = cfg.num_classes, cfg.head_channels
        self.code_names = CENTER_CODE + (VELOCITY_CODE if cfg.with_velocity else ())
        self.point_features = POINT_FEATURES + int(cfg.time_lag)
        self.pillars = PillarEncoder(cfg.grid, cfg.pillar_channels, self.point_features)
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
        if batch.points.shape[1] != self.point_features:
            raise ValueError(f"the student reads {self.point_features} point columns (time_lag={self.cfg.time_lag}), the "
                             f"batch has {batch.points.shape[1]}; build samples with InputSpec.for_student(cfg)")
        bev = self.pillars(batch.points, batch.point_batch, len(batch))
        x = self.backbone(bev)
        return StudentOutput(self.heatmap_head(x), self.box_head(x))

    # ------------------------------------------------------------------ training

    def training_loss(self, batch: Batch, step: int = 0) -> LossResult:
        """Heatmap focal + ``reg_weight`` x masked L1 regression (+ HPD when ``cfg.hpd.active(step)``);
        parts ``heatmap``, ``reg`` (+ ``hpd``, ``hpd_matches``)."""
        cfg = self.cfg
        out = self(batch)
        C = cfg.num_classes
        targets = [
            build_center_targets(b, l, self.grid, C, velocity=v, with_velocity=cfg.with_velocity,
                                 min_overlap=cfg.gaussian_overlap, min_radius=cfg.min_radius).to(out.heatmap_logits.device)
            for b, l, v in zip(batch.boxes, batch.labels, batch.velocity)
        ]
        hm_loss = heatmap_focal_loss(out.heatmap_logits, torch.stack([t.heatmap for t in targets]), self.class_weight)
        D = out.box_code.shape[1]
        pred = torch.cat([out.box_code[b].reshape(D, -1)[:, t.ind].T for b, t in enumerate(targets)])
        code_t = torch.cat([t.box_code for t in targets])
        mask = torch.cat([t.code_mask for t in targets])
        reg_loss = masked_l1(pred, code_t, mask, self.code_weight) / (code_t.shape[0] + 1e-4)
        total = cfg.heatmap_weight * hm_loss + cfg.reg_weight * reg_loss
        parts = {"heatmap": hm_loss.detach(), "reg": reg_loss.detach()}
        if cfg.hpd.active(step) and batch.teacher_proposals is not None:
            hpd = cfg.hpd
            student_props = extract_proposals(torch.sigmoid(out.heatmap_logits), self.grid, hpd.k, hpd.peak_kernel)
            loss, matches = hpd_loss(batch.teacher_proposals, student_props, hpd.radius, hpd.lambda_prior, hpd.lambda_score)
            total = total + hpd.weight * loss
            parts.update(hpd=loss.detach(), hpd_matches=float(matches))
        return LossResult(total, parts)
