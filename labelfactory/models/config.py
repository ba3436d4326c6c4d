"""Typed configurations of the teacher, the student and the training loop.

All are pydantic models with ``extra="forbid"`` so stage sections can embed them directly (a mistyped
key fails naming ``section.key``). Each has one set of defaults, the class's own: for the models the
2-CPU-core budget the stages train (teacher: 64 x 64 BEV of 1.6 m, 192 x 96 images, widths 24-48,
camera BEV + LiDAR occupancy; student: 128 x 128 BEV of 0.8 m, widths 16-32). Named presets:
``large()`` (teacher: 128 x 128 BEV of 0.8 m, 224 x 128 images, widths 32-64, camera only; student:
widths 32-64) and ``tiny()``, the test configuration (32 x 32 BEV, 64 x 32 images, width 8) that
trains in seconds. Every model predicts every class of its vocabulary (a private attribute, not a
field: the nuScenes one unless :meth:`~_DetectorModel.with_unseen` names another; the stages pass
the run's); ``unseen_classes`` only selects which class channels get the unseen classification weight.
"""

from __future__ import annotations

from typing import Literal, Self

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationInfo, field_validator, model_validator

from labelfactory.classes import NUSCENES, Vocabulary
from labelfactory.models.grid import BEVGrid


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _DetectorModel(_Model):
    """What the teacher's and the student's configs share: every class of ``vocabulary`` is
    predicted (one class channel each, in its order), and the subclass's ``unseen_classes`` get the
    classification weight ``unseen_cls_weight``."""

    _vocabulary: Vocabulary = PrivateAttr(default=NUSCENES)

    @field_validator("unseen_classes", check_fields=False)
    @classmethod
    def _unseen(cls, names: tuple[str, ...], info: ValidationInfo) -> tuple[str, ...]:
        vocabulary = (info.context or {}).get("vocabulary", NUSCENES)
        for name in names:
            vocabulary.check(name, where="unseen_classes")
        return tuple(names)

    @property
    def vocabulary(self) -> Vocabulary:
        """The classes the model predicts (the nuScenes vocabulary unless set by :meth:`with_unseen`)."""
        return self._vocabulary

    @property
    def num_classes(self) -> int:
        return len(self._vocabulary.classes)

    def class_weights(self) -> list[float]:
        """Per-class classification weight over the vocabulary: ``unseen_cls_weight`` for unseen
        classes, else 1."""
        w = [1.0] * self.num_classes
        for name in self.unseen_classes:
            w[self._vocabulary.index[name]] = float(self.unseen_cls_weight)
        return w

    def with_unseen(self, unseen_classes, vocabulary: Vocabulary | None = None) -> Self:
        """This configuration (validated again) with ``unseen_classes`` set, over ``vocabulary``
        (default: this one's), as the stages train it."""
        return self.for_vocabulary(vocabulary or self._vocabulary, {**self.model_dump(), "unseen_classes": tuple(unseen_classes)})

    @classmethod
    def for_vocabulary(cls, vocabulary: Vocabulary, data: dict) -> Self:
        """``data`` validated as this configuration over ``vocabulary``."""
        cfg = cls.model_validate(data, context={"vocabulary": vocabulary})
        cfg._vocabulary = vocabulary
        return cfg


class TeacherConfig(_DetectorModel):
    """BEVOpen3D teacher: camera BEV (optionally + LiDAR occupancy), global and local streams.

    Defaults: the 2-core budget model (64 x 64 BEV of 1.6 m over ±51.2 m, 192 x 96 images, camera
    BEV + LiDAR occupancy: the factory has the LiDAR, and box corrections need its geometry)."""

    #: the BEV raster the teacher predicts on (metres; finer cells cost time and memory quadratically).
    grid: BEVGrid = BEVGrid(cell=1.6)
    #: width in pixels every camera image is resized to before the image CNN.
    image_width: int = 192
    #: height in pixels every camera image is resized to before the image CNN.
    image_height: int = 96
    image_encoder_width: int = 24  # width of the image CNN's first stage
    image_features: int = 48  # channels lifted to BEV per height
    #: heights in [grid.z_min, grid.z_max) at which image features are sampled into BEV (Simple-BEV lifting).
    lift_heights: int = 8
    bev_channels: int = 48  # BEV_t channels = decoder width (multiple of 4)
    #: stride-2 levels of the BEV U-Net (the grid must divide by 2**bev_levels).
    bev_levels: int = 2
    #: add a LiDAR occupancy BEV to the camera BEV (false: camera only).
    lidar: bool = True
    #: height bins of the LiDAR occupancy BEV (with lidar = true).
    lidar_z_bins: int = 8
    #: LiDAR points kept per frame inside the grid (uniform subsample seeded by the frame id).
    max_points: int = 60_000
    # Global stream.
    #: heatmap peaks (top-K over classes and cells) decoded as global-stream queries per frame.
    num_queries: int = 100
    #: max-pool window (cells, odd) a heatmap peak must dominate; 1 = no suppression.
    peak_kernel: int = 3
    #: DEC_phi: "transformer" (self- and cross-attention to BEV) or "mlp" (no attention, cheapest).
    decoder_kind: Literal["transformer", "mlp"] = "transformer"
    #: layers of DEC_phi.
    decoder_layers: int = 2
    #: attention heads of DEC_phi (bev_channels must divide by it).
    decoder_heads: int = 4
    #: hidden width of DEC_phi's feed-forward blocks.
    decoder_ffn: int = 96
    memory_pool: int = 1  # BEV_t is average-pooled by this factor before cross-attention
    #: CenterPoint min overlap that sets each box's heatmap Gaussian radius (smaller = wider Gaussian).
    gaussian_overlap: float = 0.1
    #: smallest heatmap Gaussian radius, cells.
    min_radius: int = 2
    #: weight of the class (focal) cost in the global stream's Hungarian matching.
    match_cls: float = 0.15
    #: weight of the BEV centre distance (normalised by the grid extent) in the matching cost.
    match_center: float = 0.25
    #: weight of 1 - size IoU (dimensions at a common centre) in the matching cost.
    match_size: float = 0.25
    #: queries farther than this (metres, BEV) from a target may not match it; unset = no gate.
    match_max_center_distance: float | None = None
    #: queries whose size IoU with a target is below this may not match it (0 = no gate).
    match_min_size_iou: float = 0.0
    # Loss weights.
    #: classes whose channels get unseen_cls_weight; set by the teacher stage from [classes].
    unseen_classes: tuple[str, ...] = ()
    #: heatmap and classification loss weight of unseen-class channels (their targets are pseudo labels).
    unseen_cls_weight: float = 0.45
    #: weight of the heatmap focal loss in the total loss.
    heatmap_weight: float = 1.0
    #: weight of the global stream's classification loss.
    cls_weight: float = 1.0
    #: weight of the global stream's L1 box-code loss.
    box_weight: float = 0.25
    #: weight of the local stream's (and transfer probes') correction, class and flip losses.
    lambda_rect: float = 1.0
    # Local stream: LiDAR points around each query box (0 = no point encoding), its window
    # (max(scale x half extent, half extent + margin metres) per axis).
    #: LiDAR points sampled around each local query box for its point encoding (0 = none).
    local_points: int = 64
    #: that window's half extent per axis is max(scale x box half extent, half extent + margin).
    local_window_scale: float = 1.5
    #: that window's margin, metres.
    local_window_margin: float = 1.0
    # Where the centre/size part of the local correction comes from: DEC_phi's output, or a head on
    # the box-normalised point encoding alone (scale-free evidence, no class appearance). Neither
    # transfers to unseen classes on synthetic novel4 (README, "The label pool"); "points" is the
    # default because it also learned the seen classes' headings best there (trailer yaw).
    #: source of the local centre/size correction: "points" (point encoding alone) or "decoder" (DEC_phi).
    local_geometry: Literal["decoder", "points"] = "points"
    # Leave-one-seen-class-out transfer probes (labelfactory.models.transfer; need local_points > 0):
    # unseen classes get their validated correction. Off: the local stream's own, all of it.
    #: leave-one-seen-class-out probes give unseen classes a validated correction (needs local_points > 0).
    transfer_probes: bool = True
    # Inference.
    #: global-stream detections scoring below this are dropped at inference.
    score_threshold: float = 0.05
    max_log_scale: float = 2.0  # local corrections scale sizes by at most exp(±this)
    flip_threshold: float = 0.5  # a seen-class local box turns a half turn when P(flip) exceeds this

    @model_validator(mode="after")
    def _check(self) -> "TeacherConfig":
        if self.local_geometry == "points" and self.local_points == 0:
            raise ValueError("local_geometry='points' needs local_points > 0")
        if self.transfer_probes and self.local_points == 0:
            raise ValueError("transfer_probes needs local_points > 0 (the probes read the box's LiDAR points); "
                             "set transfer_probes = false")
        if self.local_points < 0 or self.local_window_scale < 1 or self.local_window_margin < 0:
            raise ValueError("local_points must be >= 0, local_window_scale >= 1 and local_window_margin >= 0, got "
                             f"{self.local_points}, {self.local_window_scale}, {self.local_window_margin}")
        if self.bev_channels % 4:
            raise ValueError(f"bev_channels must be a multiple of 4, got {self.bev_channels}")
        if self.bev_channels % self.decoder_heads:
            raise ValueError(f"bev_channels ({self.bev_channels}) must be divisible by decoder_heads ({self.decoder_heads})")
        H, W = self.grid.shape
        if H % (2**self.bev_levels) or W % (2**self.bev_levels) or H % self.memory_pool or W % self.memory_pool:
            raise ValueError(f"BEV grid {H}x{W} must be divisible by 2**bev_levels and memory_pool")
        return self

    @classmethod
    def large(cls, **overrides) -> "TeacherConfig":
        """128 x 128 BEV of 0.8 m, 224 x 128 images, widths 32-64, camera BEV only."""
        base = dict(grid=BEVGrid(), image_width=224, image_height=128, image_encoder_width=32, image_features=64,
                    bev_channels=64, decoder_ffn=128, memory_pool=2, lidar=False)
        return cls(**{**base, **overrides})

    @classmethod
    def tiny(cls, **overrides) -> "TeacherConfig":
        """The test configuration: 32 x 32 BEV of 0.8 m, 64 x 32 images, widths 8-16, camera BEV only."""
        base = dict(
            grid=BEVGrid.tiny(), image_width=64, image_height=32, image_encoder_width=8, image_features=8,
            lift_heights=4, bev_channels=16, bev_levels=1, lidar=False, lidar_z_bins=4, max_points=4000, num_queries=16,
            decoder_layers=1, decoder_heads=2, decoder_ffn=32, memory_pool=2, local_points=16,
        )
        return cls(**{**base, **overrides})

    @property
    def needs_points(self) -> bool:
        """Whether the model reads LiDAR points (occupancy BEV or the local point encoding)."""
        return self.lidar or self.local_points > 0


class HPDConfig(_Model):
    """Heatmap Proposal Distillation (BEVOpen3D eq. 13) schedule and weights."""

    #: distil the teacher's heatmap proposals (teacher_heatmaps) into the student's heatmap.
    enabled: bool = False
    #: training steps before HPD starts.
    warmup_steps: int = 200
    interval: int = 1  # apply every ``interval`` steps after the warm-up
    #: top-K heatmap proposals of the student matched to the teacher's.
    k: int = 100
    radius: float = 2.0  # rho, metres
    #: weight of the squared class-probability distance of a matched pair.
    lambda_prior: float = 1.0
    #: weight of the absolute peak-confidence difference of a matched pair.
    lambda_score: float = 1.0
    #: weight of the HPD loss in the student's total loss.
    weight: float = 1.0
    #: max-pool window (cells, odd) of the student's proposal peaks.
    peak_kernel: int = 3

    def active(self, step: int) -> bool:
        """Whether HPD applies at 0-based training ``step``."""
        return self.enabled and step >= self.warmup_steps and (step - self.warmup_steps) % max(self.interval, 1) == 0


class StudentConfig(_DetectorModel):
    """LiDAR-only CenterPoint-style student. Defaults: the 2-core budget model (128 x 128 BEV of
    0.8 m over ±51.2 m, widths 16-32)."""

    #: the BEV raster the student predicts on (metres; finer cells cost time and memory quadratically).
    grid: BEVGrid = BEVGrid()
    #: LiDAR points kept per frame inside the grid (uniform subsample seeded by the frame id).
    max_points: int = 60_000
    #: feature channels of the PointPillars encoder.
    pillar_channels: int = 16
    #: base width of the BEV U-Net (doubling per level, capped at 4x).
    backbone_channels: int = 32
    #: stride-2 levels of the BEV U-Net (the grid must divide by 2**backbone_levels).
    backbone_levels: int = 2
    #: residual blocks per U-Net level.
    backbone_blocks: int = 1
    #: width of the heatmap and box heads.
    head_channels: int = 32
    #: also regress velocity (vx, vy, m/s), supervised where a label has one; else velocity is NaN.
    with_velocity: bool = False
    #: the pillar features carry each point's time lag (seconds before the keyframe), the motion
    #: that velocity is read from; set by the student stage when its frames accumulate past sweeps
    #: (dataset.sweeps > 1). Left out of the dumped config (and its hashes) when false.
    time_lag: bool = Field(default=False, exclude_if=lambda v: not v)
    #: CenterPoint min overlap that sets each box's heatmap Gaussian radius (smaller = wider Gaussian).
    gaussian_overlap: float = 0.1
    #: smallest heatmap Gaussian radius, cells.
    min_radius: int = 2
    #: classes whose channels get unseen_cls_weight; set by the student stage from [classes].
    unseen_classes: tuple[str, ...] = ()
    #: heatmap loss weight of unseen-class channels (their targets are pseudo labels).
    unseen_cls_weight: float = 1.0
    #: weight of the heatmap focal loss in the total loss.
    heatmap_weight: float = 1.0
    #: weight of the masked L1 box-code regression loss.
    reg_weight: float = 0.25
    #: weight of the velocity components within the regression loss (with_velocity).
    velocity_code_weight: float = 0.2
    # Decoding.
    #: max-pool window (cells, odd) a heatmap peak must dominate; 1 = no suppression.
    peak_kernel: int = 3
    #: heatmap peaks decoded per frame before the score threshold and NMS.
    pre_max: int = 500
    #: decoded boxes below this score are dropped (the predict stage passes its own threshold).
    score_threshold: float = 0.1
    #: BEV IoU above which class-aware rotated NMS drops the lower-scoring box.
    nms_iou: float = 0.2
    #: boxes kept per frame after NMS.
    max_detections: int = 200
    #: Heatmap Proposal Distillation from the teacher (off by default).
    hpd: HPDConfig = HPDConfig()

    @model_validator(mode="after")
    def _check(self) -> "StudentConfig":
        H, W = self.grid.shape
        if H % (2**self.backbone_levels) or W % (2**self.backbone_levels):
            raise ValueError(f"BEV grid {H}x{W} must be divisible by 2**backbone_levels")
        return self

    def with_time_lag(self, time_lag: bool) -> "StudentConfig":
        """This configuration with ``time_lag`` set (the student stage's, from its frames' sweeps)."""
        return self.for_vocabulary(self.vocabulary, {**self.model_dump(), "time_lag": bool(time_lag)})

    @classmethod
    def large(cls, **overrides) -> "StudentConfig":
        """Widths 32-64 on the default grid."""
        return cls(**{**dict(pillar_channels=32, backbone_channels=64, head_channels=64), **overrides})

    @classmethod
    def tiny(cls, **overrides) -> "StudentConfig":
        """The test configuration: 32 x 32 BEV of 0.8 m, widths 8-16, HPD from the first step when enabled."""
        base = dict(
            grid=BEVGrid.tiny(), max_points=4000, pillar_channels=8, backbone_channels=16, backbone_levels=1,
            head_channels=16, pre_max=64, max_detections=32,
            hpd=HPDConfig(k=16, warmup_steps=0),
        )
        return cls(**{**base, **overrides})


class TrainConfig(_Model):
    """The generic training loop: AdamW, linear warm-up then cosine decay, gradient clipping."""

    #: training steps at most (the stage's epochs may stop it earlier).
    steps: int = 2000
    #: peak AdamW learning rate.
    lr: float = 2e-3
    #: AdamW weight decay.
    weight_decay: float = 1e-2
    #: linear warm-up steps before the cosine decay (capped at a fifth of the steps).
    warmup_steps: int = 50
    #: learning rate at the end of the cosine decay, as a fraction of lr.
    min_lr_ratio: float = 0.05
    #: gradient-norm clipping threshold per parameter group (0 = no clipping).
    grad_clip: float = 10.0
    #: seed of the frame order of the batches and of the training RNG.
    seed: int = 0
    #: steps between checkpoints in the fit work directory (a killed run resumes from the last).
    checkpoint_every: int = 200
    #: newest checkpoints kept; older ones are deleted.
    keep_checkpoints: int = 2
    #: steps between refreshes of the losses shown with the training progress.
    log_every: int = 10
