"""BEVOpen3D teacher: camera BEV features, a global (heatmap-query) stream and a local (GBS-query) stream.

``BEV_t``: a stride-8 image CNN on every camera, Simple-BEV lifting over ``lift_heights`` heights
(+ the camera-coverage map and, with ``lidar=True``, a LiDAR occupancy BEV), then a BEV U-Net.

*Global stream*: a 1x1 conv gives per-class centre heatmaps (CenterPoint Gaussian targets, focal loss);
the top-K peaks become queries (BEV_t at the peak cell + an embedding of the peak class + the
sinusoidal encoding of the cell), decoded by the shared DEC_phi into class logits and a box code
:data:`~labelfactory.models.box_coder.CENTER_CODE`. Queries are assigned to the target pool (seen GT + unseen GBS proposals) by
class-aware Hungarian matching; losses: sigmoid focal classification (per-class weights, 0.45 for
unseen classes by default) and L1 on the box code.

*Local stream* (Seen-Guided Local Query): each GBS box is rasterised on the grid, BEV_t is max-pooled
over its cells, an embedding of its geometry, an encoding of the LiDAR points around it in its own
normalised frame (:mod:`labelfactory.models.box_points`) and the encoding of its centre cell are
added, and the same DEC_phi predicts class logits and the correction
:data:`~labelfactory.models.box_coder.LOCAL_CODE` plus a
heading-flip logit. Supervised by the matched seen GT (smooth-L1 + focal, BCE for the flip), weight
``lambda_rect``: matched proposals learn their GT's class and box, unmatched seen-class proposals
learn "background", unmatched unseen-class proposals are ignored (nothing to judge them against).

The correction has to transfer from seen to unseen classes, so everything it is computed from and
expressed in is relative to the box, not to a class (our additions to the paper's local query,
measured in README, ``report pool``): centre offsets are in the box frame in units of the box's own
length/width/height, the point encoding sees box-normalised coordinates, and the yaw is split the
way SECOND's direction classifier splits it — a residual modulo a half turn (sin/cos) and a
binary "the heading points the other way" logit — because GBS headings are mostly right or
exactly reversed (a front/back coin flip), which a sin/cos regression averages into nonsense.
Flip and residual-yaw losses are masked for classes whose heading is undefined
(heading rule ``none`` of the vocabulary) or half-turn symmetric (no flip).

*Transfer probes* (:mod:`labelfactory.models.transfer`, ``transfer_probes``): one small point-only
correction network per seen class, trained on every other seen class, predicts that class out of
fold; unseen classes are corrected by the probes' ensemble, shrunk per component as far as the
out-of-fold errors validate it (:attr:`BEVTeacher.transfer_calibration`, calibrated by the teacher
stage, saved with the weights), after the class-agnostic return cover the same calibration chose
(:mod:`labelfactory.models.cover`). Seen classes get the local stream's own correction.

The class holds the layers, ``forward`` and the loss; box codes live in
:mod:`labelfactory.models.box_coder`, decoding a frozen teacher's output into boxes in
:mod:`labelfactory.models.teacher_decode`. Forward and loss keep tensors tensors: the batch's host
arrays enter as tensors, and only the Hungarian matcher (:mod:`labelfactory.models.assign`) reads
its cost on the host.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from labelfactory.classes import Vocabulary
from labelfactory.models.assign import MatchWeights, hungarian_assign, matching_cost
from labelfactory.models.batch import Batch, LocalQueries
from labelfactory.models.box_coder import decode_center, encode_center, encode_correction, long_side_first
from labelfactory.models.box_points import BoxPointEncoder, gather_box_points
from labelfactory.models.config import TeacherConfig
from labelfactory.models.decoder import QueryDecoder, prediction_head
from labelfactory.models.encoders import BEVUNet, ImageEncoder, conv_block, lidar_occupancy
from labelfactory.models.heatmap import PRIOR_BIAS, Peaks, build_center_targets, gather_cells, heatmap_focal_loss, topk_peaks
from labelfactory.models.losses import LossResult, masked_l1, masked_smooth_l1, sigmoid_focal_loss
from labelfactory.models.posenc import sinusoidal_2d
from labelfactory.models.rasterize import box_cells, box_max_pool, window_span
from labelfactory.models.transfer import TransferCalibration, TransferProbes
from labelfactory.models.view_transform import lift_heights, lift_to_bev

def heading_masks(vocabulary: Vocabulary) -> tuple[torch.Tensor, torch.Tensor]:
    """Per class of ``vocabulary`` (C,) bool: whether the yaw is defined at all, and whether its half
    turn (flip) is."""
    yaw = torch.tensor([vocabulary.has_heading(c) for c in vocabulary.classes])
    flip = torch.tensor([vocabulary.has_direction(c) for c in vocabulary.classes])
    return yaw, flip


def box_geometry(boxes: torch.Tensor) -> torch.Tensor:
    """Translation-free geometry of boxes (M, 7) -> (M, 6): ``z, log l, log w, log h, sin yaw, cos yaw``."""
    return torch.cat([boxes[:, 2:3], torch.log(boxes[:, 3:6]), boxes[:, 6:7].sin(), boxes[:, 6:7].cos()], dim=1)


@dataclass
class GlobalOutput:
    """Global-stream output: ``peaks`` (B, K) query cells/classes/heatmap scores, ``logits`` (B, K, C),
    ``box_code`` (B, K, 8) in :data:`~labelfactory.models.box_coder.CENTER_CODE` at the peaks' cell centres."""

    peaks: Peaks
    logits: torch.Tensor
    box_code: torch.Tensor


@dataclass
class LocalOutput:
    """Local-stream output over all frames' proposals concatenated (M rows): ``logits`` (M, C),
    ``correction`` (M, 8) in :data:`~labelfactory.models.box_coder.LOCAL_CODE`, ``flip_logit`` (M,),
    ``batch_index`` (M,), ``has_cells`` (M,) bool, ``boxes`` (M, 7) inputs as the stream sees them and
    ``swapped`` (M,) bool where that is :func:`~labelfactory.models.box_coder.long_side_first` of the
    query box; with transfer probes, their ``probe_correction`` (K, M, 8) and ``probe_flip_logit`` (K, M)."""

    logits: torch.Tensor
    correction: torch.Tensor
    flip_logit: torch.Tensor
    batch_index: torch.Tensor
    has_cells: torch.Tensor
    boxes: torch.Tensor
    swapped: torch.Tensor
    probe_correction: torch.Tensor | None = None
    probe_flip_logit: torch.Tensor | None = None


@dataclass
class TeacherOutput:
    bev: torch.Tensor  # (B, ch, H, W) BEV_t
    heatmap_logits: torch.Tensor  # (B, C, H, W)
    global_: GlobalOutput
    local: LocalOutput | None


class BEVTeacher(nn.Module):
    """The BEVOpen3D teacher. ``forward(batch) -> TeacherOutput``; ``training_loss(batch) -> LossResult``
    (decoding: :func:`labelfactory.models.teacher_decode.predict`)."""

    kind = "teacher"

    def __init__(self, cfg: TeacherConfig):
        super().__init__()
        self.cfg = cfg
        C, ch = cfg.num_classes, cfg.bev_channels
        self.grid = cfg.grid
        self.image_encoder = ImageEncoder(cfg.image_encoder_width, cfg.image_features)
        self.register_buffer("heights", lift_heights(cfg.grid, cfg.lift_heights), persistent=False)
        in_ch = cfg.image_features * cfg.lift_heights + 1 + (cfg.lidar_z_bins if cfg.lidar else 0)
        self.bev_reduce = conv_block(in_ch, ch, kernel=1)  # heights x features -> BEV channels (Simple-BEV)
        self.bev_encoder = BEVUNet(ch, ch, ch, levels=cfg.bev_levels)
        self.heatmap_head = nn.Conv2d(ch, C, 1)
        nn.init.constant_(self.heatmap_head.bias, PRIOR_BIAS)
        self.class_embed = nn.Linear(C, ch)
        self.geometry_embed = nn.Sequential(nn.Linear(6, ch), nn.ReLU(inplace=True), nn.Linear(ch, ch))
        self.decoder = QueryDecoder(ch, cfg.decoder_layers, cfg.decoder_heads, cfg.decoder_ffn, cfg.decoder_kind)
        self.cls_head = prediction_head(ch, C, PRIOR_BIAS)
        self.global_box_head = prediction_head(ch, 8)
        self.box_point_encoder = BoxPointEncoder(ch) if cfg.local_points else None
        self.evidence_head = prediction_head(ch, 6, 0.0) if cfg.local_geometry == "points" else None
        if self.evidence_head is not None:
            with torch.no_grad():
                self.evidence_head[-1].weight.mul_(0.01)
        # Identity correction (sin 0, cos 1) and a flip prior of sigmoid(-2) = 0.12.
        self.local_box_head = prediction_head(ch, 9, [0.0] * 7 + [1.0, -2.0])
        with torch.no_grad():
            self.local_box_head[-1].weight.mul_(0.01)  # start near the identity correction
        self.register_buffer("class_weight", torch.tensor(cfg.class_weights()), persistent=False)
        unseen = torch.zeros(C, dtype=torch.bool)
        unseen[[cfg.vocabulary.index[c] for c in cfg.unseen_classes]] = True
        self.register_buffer("unseen_mask", unseen, persistent=False)
        seen = tuple(i for i, c in enumerate(cfg.vocabulary.classes) if c not in cfg.unseen_classes)
        self.transfer_probes = TransferProbes(ch, seen) if cfg.transfer_probes and len(seen) > 1 else None
        # How much of the probes' correction unseen classes get (center, size, yaw shrinkage, flip
        # threshold): all of it until :meth:`set_transfer` stores a calibration (saved with the weights).
        self.register_buffer("transfer", TransferCalibration().as_tensor())
        yaw_defined, flip_defined = heading_masks(cfg.vocabulary)
        self.register_buffer("yaw_defined", yaw_defined, persistent=False)
        self.register_buffer("flip_defined", flip_defined, persistent=False)
        self.register_buffer("footprint_only", ~flip_defined, persistent=False)  # described long_side_first
        # Encodings of the pooled memory cells, at their centres in full-grid cell coordinates.
        H, W = cfg.grid.shape
        p = cfg.memory_pool
        gy, gx = torch.meshgrid(torch.arange(H // p), torch.arange(W // p), indexing="ij")
        centres = (torch.stack([gx, gy], dim=-1).float() + 0.5) * p
        self.register_buffer("memory_pos", sinusoidal_2d(centres, ch, (H, W)).reshape(1, -1, ch), persistent=False)

    # ------------------------------------------------------------------ features

    def bev_features(self, batch: Batch) -> torch.Tensor:
        """BEV_t (B, bev_channels, H, W)."""
        if batch.images is None:
            raise ValueError("the teacher needs camera images; build samples with InputSpec.for_teacher(cfg)")
        B, N = batch.images.shape[:2]
        feats = self.image_encoder(batch.images.flatten(0, 1))
        feats = feats.view(B, N, *feats.shape[1:])
        lifted, coverage = lift_to_bev(
            feats, batch.intrinsics, batch.lidar2cam, batch.camera_valid, batch.image_size, self.grid, self.heights
        )
        parts = [lifted, coverage]
        if self.cfg.lidar:
            if batch.points is None:
                raise ValueError("teacher.lidar is on but the batch has no points; build samples with InputSpec.for_teacher(cfg)")
            parts.append(lidar_occupancy(batch.points, batch.point_batch, B, self.grid, self.cfg.lidar_z_bins))
        return self.bev_encoder(self.bev_reduce(torch.cat(parts, dim=1)))

    def _memory(self, bev: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        if self.cfg.decoder_kind != "transformer":
            return None, None
        pooled = F.avg_pool2d(bev, self.cfg.memory_pool) if self.cfg.memory_pool > 1 else bev
        memory = pooled.flatten(2).transpose(1, 2)
        return memory, self.memory_pos.expand(bev.shape[0], -1, -1)

    # ------------------------------------------------------------------ streams

    def global_stream(self, bev: torch.Tensor, heatmap_logits: torch.Tensor, memory) -> GlobalOutput:
        """Top-K heatmap peaks as queries through DEC_phi."""
        peaks = topk_peaks(torch.sigmoid(heatmap_logits).detach(), self.cfg.num_queries, self.cfg.peak_kernel)
        q = gather_cells(bev, peaks.iy, peaks.ix)
        q = q + self.class_embed(F.one_hot(peaks.labels, self.cfg.num_classes).to(q.dtype))
        pos = sinusoidal_2d(peaks.cell_centers(), self.cfg.bev_channels, self.grid.shape)
        valid = torch.ones(q.shape[:2], dtype=torch.bool, device=q.device)
        x = self.decoder(q, pos, valid, *memory)
        return GlobalOutput(peaks, self.cls_head(x), self.global_box_head(x))

    def local_stream(self, bev: torch.Tensor, batch: Batch, memory) -> LocalOutput | None:
        """Seen-Guided Local Query on every frame's GBS boxes (None when the batch has none)."""
        local = batch.local
        counts = [0 if q is None else len(q) for q in local]
        if sum(counts) == 0:
            return None
        frames = query_frames(batch)
        labels = torch.from_numpy(np.concatenate([q.labels for q in frames])).to(bev.device)
        host_raw = torch.from_numpy(np.concatenate([q.boxes for q in frames]))
        raw = host_raw.to(bev.device)
        # The widest cell window, read on the host (+1 covers a last-ulp difference on the device).
        span = window_span(host_raw.to(bev.dtype), self.grid) + 1
        swapped = self.footprint_only[labels] & (raw[:, 4] > raw[:, 3])
        boxes = long_side_first(raw, swapped).to(bev.dtype)
        batch_index = torch.repeat_interleave(torch.arange(len(local), device=bev.device), torch.tensor(counts, device=bev.device),
                                              output_size=sum(counts))  # counts are host ints: no device sync
        pooled, has_cells = box_max_pool(bev, box_cells(boxes, self.grid, span), batch_index)
        q = pooled + self.geometry_embed(box_geometry(boxes))
        bp = None
        if self.box_point_encoder is not None:
            if batch.points is None:
                raise ValueError("teacher.local_points is on but the batch has no points; build samples with "
                                 "InputSpec.for_teacher(cfg)")
            cfg = self.cfg
            bp = gather_box_points(batch.points, batch.point_batch, boxes, batch_index, cfg.local_points,
                                   cfg.local_window_scale, cfg.local_window_margin, num_frames=len(local))
            point_feat = self.box_point_encoder(bp)
            q = q + point_feat
        centre_cell = torch.floor(self.grid.world_to_cell(boxes[:, :2])) + 0.5
        pos = sinusoidal_2d(centre_cell, self.cfg.bev_channels, self.grid.shape)
        # Pad to (B, M_max, ch) so that DEC_phi's self-attention stays within a frame.
        B, m_max, ch = len(local), max(counts), q.shape[1]
        slot = torch.cat([torch.arange(c, device=bev.device) for c in counts])
        q_pad = q.new_zeros(B, m_max, ch)
        pos_pad = q.new_zeros(B, m_max, ch)
        valid = torch.zeros(B, m_max, dtype=torch.bool, device=bev.device)
        q_pad[batch_index, slot] = q
        pos_pad[batch_index, slot] = pos
        valid[batch_index, slot] = True
        x = self.decoder(q_pad, pos_pad, valid, *memory)[batch_index, slot]
        box_out = self.local_box_head(x)
        correction = box_out[:, :8]
        if self.evidence_head is not None:  # centre and size from the point evidence alone
            correction = torch.cat([self.evidence_head(point_feat), box_out[:, 6:8]], dim=1)
        probe_corr, probe_flip = self.transfer_probes(bp) if self.transfer_probes is not None else (None, None)
        return LocalOutput(self.cls_head(x), correction, box_out[:, 8], batch_index, has_cells, boxes, swapped,
                           probe_corr, probe_flip)

    def forward(self, batch: Batch) -> TeacherOutput:
        bev = self.bev_features(batch)
        heatmap_logits = self.heatmap_head(bev)
        memory = self._memory(bev)
        return TeacherOutput(bev, heatmap_logits, self.global_stream(bev, heatmap_logits, memory),
                             self.local_stream(bev, batch, memory))

    # ------------------------------------------------------------------ losses

    def training_loss(self, batch: Batch, step: int = 0) -> LossResult:
        """Total loss and its named parts for one batch: ``heatmap``, ``global_cls``, ``global_box``,
        ``matched`` (global matches), with local queries ``local_cls``/``local_box``/``local_flip``, with
        transfer probes ``probe_box``/``probe_flip``. ``step`` is unused (uniform loop API)."""
        out = self(batch)
        cfg = self.cfg
        C = cfg.num_classes
        targets = [
            build_center_targets(b, l, self.grid, C, min_overlap=cfg.gaussian_overlap,
                                 min_radius=cfg.min_radius).to(out.heatmap_logits.device)
            for b, l in zip(batch.boxes, batch.labels)
        ]
        hm_loss = heatmap_focal_loss(out.heatmap_logits, torch.stack([t.heatmap for t in targets]), self.class_weight)
        g_cls, g_box, n_pos = self._global_loss(out.global_, batch, [t.keep for t in targets])
        parts = {"heatmap": hm_loss, "global_cls": g_cls, "global_box": g_box}
        total = cfg.heatmap_weight * hm_loss + cfg.cls_weight * g_cls + cfg.box_weight * g_box
        if out.local is not None:
            l_cls, l_box, l_flip, p_box, p_flip = self._local_loss(out.local, batch)
            parts.update(local_cls=l_cls, local_box=l_box, local_flip=l_flip)
            total = total + cfg.lambda_rect * (l_cls + l_box + l_flip)
            if out.local.probe_correction is not None:  # probes: their own parameters only (raw point inputs)
                parts.update(probe_box=p_box, probe_flip=p_flip)
                total = total + cfg.lambda_rect * (p_box + p_flip)
        logged = {k: v.detach() for k, v in parts.items()}
        logged["matched"] = float(n_pos)
        return LossResult(total, logged)

    def _global_loss(self, out: GlobalOutput, batch: Batch, keeps: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, int]:
        cfg = self.cfg
        weights = MatchWeights(cfg.match_cls, cfg.match_center, cfg.match_size, cfg.match_max_center_distance,
                               cfg.match_min_size_iou)
        pred_boxes = decode_center(out.box_code, out.peaks.cell_centers(), self.grid).detach()
        cls_target = torch.zeros_like(out.logits)
        rows_b, rows_q, gt_rows = [], [], []
        for b in range(out.logits.shape[0]):
            gt = batch.boxes[b][keeps[b]]
            gl = batch.labels[b][keeps[b]]
            cost = matching_cost(out.logits[b], pred_boxes[b], out.peaks.labels[b], gt, gl, self.grid.extent, weights)
            qi, gj = hungarian_assign(cost)
            cls_target[b, torch.from_numpy(qi), torch.from_numpy(gl[gj])] = 1.0
            rows_b.append(np.full(qi.size, b))
            rows_q.append(qi)
            gt_rows.append(gt[gj])
        n_pos = int(sum(q.size for q in rows_q))
        norm = max(n_pos, 1)
        cls_loss = sigmoid_focal_loss(out.logits, cls_target, self.class_weight) / norm
        if n_pos == 0:
            return cls_loss, out.box_code.sum() * 0.0, 0
        bi = torch.from_numpy(np.concatenate(rows_b))
        qi = torch.from_numpy(np.concatenate(rows_q))
        gt = torch.from_numpy(np.concatenate(gt_rows)).to(out.box_code.device, out.box_code.dtype)
        code_t = encode_center(gt, out.peaks.cell_centers()[bi, qi], self.grid)
        pred = out.box_code[bi, qi]
        box_loss = masked_l1(pred, code_t, torch.ones_like(pred)) / norm
        return cls_loss, box_loss, n_pos

    def _local_loss(self, out: LocalOutput, batch: Batch) -> tuple[torch.Tensor, ...]:
        """Local classification, box (:data:`~labelfactory.models.box_coder.LOCAL_CODE`) and flip
        losses, normalised by the matches, and the transfer probes' box and flip losses (each probe:
        every matched row but its class's)."""
        frames = query_frames(batch)
        matched, t_labels = matched_targets(out, frames)
        proposal_labels = torch.from_numpy(np.concatenate([q.labels for q in frames])).to(out.logits.device)
        cls_target = torch.zeros_like(out.logits)
        rows = torch.nonzero(matched).squeeze(1)
        cls_target[rows, t_labels[rows]] = 1.0
        # Unmatched proposals of seen classes are GBS false positives (background targets); unmatched
        # proposals of unseen classes have no GT to be judged against and get no local loss.
        judged = matched | ~self.unseen_mask[proposal_labels]
        use = (out.has_cells & judged).to(out.logits.dtype)[:, None]
        norm = matched.sum().clamp(min=1)
        cls_loss = sigmoid_focal_loss(out.logits, cls_target, use * self.class_weight) / norm
        if rows.numel() == 0:
            zero = out.correction.sum() * 0.0 + out.flip_logit.sum() * 0.0
            if out.probe_correction is not None:
                zero = zero + out.probe_correction.sum() * 0.0 + out.probe_flip_logit.sum() * 0.0
            return cls_loss, zero, zero, zero, zero
        targets = targets_long_side_first(frames, self.footprint_only).to(out.boxes.dtype)
        code_t, flip_t = encode_correction(out.boxes[rows], targets[rows])
        labels = t_labels[rows]
        weight = torch.ones_like(code_t)
        weight[:, 6:8] = self.yaw_defined[labels].to(weight.dtype)[:, None]
        box_loss = masked_smooth_l1(out.correction[rows], code_t, weight) / norm
        flip_w = self.flip_defined[labels].to(code_t.dtype)
        flip_loss = (F.binary_cross_entropy_with_logits(out.flip_logit[rows], flip_t.to(code_t.dtype), reduction="none")
                     * flip_w).sum() / norm
        if out.probe_correction is None:
            return cls_loss, box_loss, flip_loss, box_loss * 0.0, flip_loss * 0.0
        held = self.transfer_probes.held_out_index
        # (K, R): probe j never sees class j (nor, whatever the caller passes, an unseen class).
        keep = ((labels[None, :] != held[:, None]) & ~self.unseen_mask[labels][None, :]).to(code_t.dtype)
        p_norm = keep.sum(dim=1).clamp(min=1.0)
        pc = out.probe_correction[:, rows]
        p_box = F.smooth_l1_loss(pc, code_t.expand_as(pc), reduction="none", beta=1.0 / 9.0) * weight * keep[..., None]
        p_flip = F.binary_cross_entropy_with_logits(out.probe_flip_logit[:, rows], flip_t.to(code_t.dtype).expand(len(held), -1),
                                                    reduction="none") * flip_w * keep
        return cls_loss, box_loss, flip_loss, (p_box.sum(dim=(1, 2)) / p_norm).sum(), (p_flip.sum(dim=1) / p_norm).sum()

    def grad_clip_groups(self) -> list[list[nn.Parameter]]:
        """The transfer probes are clipped apart from the teacher, so that their (summed, K-fold)
        gradients never shrink the teacher's own steps."""
        if self.transfer_probes is None:
            return [list(self.parameters())]
        probe = {id(p) for p in self.transfer_probes.parameters()}
        return [[p for p in self.parameters() if id(p) not in probe], list(self.transfer_probes.parameters())]

    @property
    def transfer_calibration(self) -> TransferCalibration:
        """What of the local correction unseen classes get (:mod:`labelfactory.models.transfer`)."""
        return TransferCalibration.from_tensor(self.transfer)

    def set_transfer(self, calibration: TransferCalibration) -> None:
        self.transfer.copy_(calibration.as_tensor())


def query_frames(batch: Batch) -> list[LocalQueries]:
    """The batch's local queries of the frames that have any, in batch order (the row order of
    :class:`LocalOutput`)."""
    return [q for q in batch.local if q is not None and len(q)]


def matched_targets(out: LocalOutput, frames: list[LocalQueries]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per local row (M,): whether it has a GT target and lies on the grid, and its target class
    (-1 where unmatched)."""
    device = out.has_cells.device
    matched = torch.from_numpy(np.concatenate([q.matched for q in frames])).to(device) & out.has_cells
    return matched, torch.from_numpy(np.concatenate([q.target_labels for q in frames])).to(device)


def targets_long_side_first(frames: list[LocalQueries], footprint_only: torch.Tensor) -> torch.Tensor:
    """The frames' local target boxes (M, 7) float64, those of footprint-only query classes
    (``footprint_only`` (C,) bool) described long side first by their own shape (like their query
    boxes, so that a correction never has to learn a change of description); NaN rows stay NaN."""
    targets = torch.from_numpy(np.concatenate([q.target_boxes for q in frames])).to(footprint_only.device)
    labels = torch.from_numpy(np.concatenate([q.labels for q in frames])).to(footprint_only.device)
    return long_side_first(targets, footprint_only[labels] & (targets[:, 4] > targets[:, 3]))
