"""Leave-one-seen-class-out transfer of the teacher's local correction to unseen classes.

The local stream learns how GBS boxes are wrong on *seen* classes; on *unseen* ones that
knowledge may or may not hold, and without unseen GT nothing says which. **Transfer probes** make
it measurable: one small correction network per seen class, trained on every seen class but its
own, so that each seen class is predicted by a model that never saw it — exactly the position
of an unseen class. The probes see only what carries over between classes by construction: the
LiDAR points around the box in its own normalised frame (their own point encoders, nothing shared
with the teacher), so the validation is a true leave-one-class-out.

Unseen classes are corrected by the probes' ensemble (mean correction, mean flip probability),
shrunk per component by a calibration chosen on the out-of-fold predictions with the devkit's
errors (as in ``report pool``): the centre offset (BEV centre distance, m), the size scaling
(``1 - IoU`` of the aligned boxes), the yaw residual — each scaled by a shrinkage ``alpha`` in
[0, 1] — and the heading flip (applied when ``P(flip)`` exceeds its threshold, 1 = never). Each
is chosen on :data:`ALPHAS` / :data:`FLIP_THRESHOLDS` to minimise the mean over held-out classes
(class-balanced: an unseen class is a new class, not more cars) among the settings that make *no*
held-out class more than :data:`MAX_HARM` worse — a correction that helps cars and trailers but
hurts construction vehicles would hurt some unseen class too — ties to the smaller change, so a
component that hurts some held-out class is not applied. The calibration validates single probes
(each held-out class has exactly one probe that never saw it); an unseen class has K such probes,
and gets their mean — an ensemble, whose averaged corrections and flip probabilities are, if
anything, smaller than a single probe's, so the validated shrinkages and threshold err on the safe
side. Seen classes keep the teacher's own local correction (camera BEV + points, trained on them).

Before the probes' correction, an unseen box gets the **return cover**
(:mod:`labelfactory.models.cover`): shifted so that its faces enclose the LiDAR returns around them
(margin and cap from :data:`COVER_MARGINS` x :data:`COVER_CAPS`, or off) and its top raised to the
highest return (:data:`TOP_MARGINS`, or off). The cover has no learned or class-specific part —
three numbers — so every seen class is held out from it; they are chosen first, by the same
rule (centre error for the shift, scale error for the top), and the shrinkages after it, on the
covered boxes. "No class more than :data:`MAX_HARM` worse" is always against the GBS box itself.

Our addition to BEVOpen3D; README ("The label pool") has the measurements that motivated it:
corrections read from the teacher's shared features fit seen classes and do not transfer.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from labelfactory.classes import NUSCENES, Vocabulary
from labelfactory.eval.nuscenes import box_errors, mean_error
from labelfactory.models.box_coder import apply_correction
from labelfactory.models.box_points import BoxPointEncoder, BoxPoints
from labelfactory.models.cover import ReturnExtremes, cover_returns
from labelfactory.models.decoder import prediction_head

#: Shrinkage values tried for the centre, size and yaw-residual components.
ALPHAS: tuple[float, ...] = tuple(np.round(np.linspace(0.0, 1.0, 11), 2))
#: Flip thresholds tried (1.0: never flip).
FLIP_THRESHOLDS: tuple[float, ...] = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
#: A held-out class needs this many out-of-fold pairs to vote in the calibration.
MIN_PAIRS = 10
#: A setting is allowed only if no held-out class gets more than this much (relative) worse.
MAX_HARM = 0.02
#: Return cover (:mod:`labelfactory.models.cover`) settings tried: shift margins x caps (metres)
#: and top margins (metres); "off" is always tried first.
COVER_MARGINS: tuple[float, ...] = (0.0, 0.05, 0.1, 0.15)
COVER_CAPS: tuple[float, ...] = (0.1, 0.25, 0.5)
TOP_MARGINS: tuple[float, ...] = (0.0, 0.05, 0.1)
#: The windows (cap + margin) the calibration needs the return extremes of.
COVER_REACHES: tuple[float, ...] = tuple(sorted({round(c + m, 6) for c in COVER_CAPS for m in COVER_MARGINS}))


@dataclass(frozen=True)
class TransferCalibration:
    """What unseen classes get: the return cover of their GBS box (:mod:`labelfactory.models.cover`:
    shift ``cover_margin``/``cover_cap`` metres, 0 cap = no shift; top ``top_margin`` metres, negative
    = no rise), then the probes' correction with the centre offset, log size scaling and yaw residual
    shrunk by ``center``/``size``/``yaw`` (each in [0, 1]) and the flip threshold (1 = never).
    ``per_class``: the held-out classes' errors behind the choice (GBS, cover alone, full correction,
    chosen)."""

    center: float = 1.0
    size: float = 1.0
    yaw: float = 1.0
    flip_threshold: float = 0.5
    cover_margin: float = 0.0
    cover_cap: float = 0.0
    top_margin: float = -1.0
    per_class: dict = field(default_factory=dict, compare=False)

    @property
    def top(self) -> float | None:
        """The top margin, None when the top is not raised."""
        return None if self.top_margin < 0 else self.top_margin

    @property
    def reach(self) -> float:
        """The window margin (m) the shift needs the return extremes of (as in :data:`COVER_REACHES`)."""
        return round(self.cover_cap + self.cover_margin, 6)

    def as_tensor(self) -> torch.Tensor:
        return torch.tensor([self.center, self.size, self.yaw, self.flip_threshold, self.cover_margin, self.cover_cap,
                             self.top_margin], dtype=torch.float64)

    @classmethod
    def from_tensor(cls, t: torch.Tensor) -> "TransferCalibration":
        return cls(*(float(v) for v in t.tolist()))

    def cover(self, boxes: np.ndarray, extremes: ReturnExtremes) -> np.ndarray:
        """``boxes`` (M, 7) with this calibration's return cover applied."""
        return cover_returns(boxes, extremes, self.cover_margin, self.cover_cap, self.top)

    def to_json(self) -> dict:
        return asdict(self) | {"top_margin": self.top}


def scale_correction(correction: np.ndarray, center: float, size: float, yaw: float) -> np.ndarray:
    """A :data:`~labelfactory.models.box_coder.LOCAL_CODE` correction (M, 8) with its centre offsets,
    log size ratios and yaw residual angle multiplied by the given shrinkages."""
    out = np.array(correction, dtype=np.float64, copy=True)
    out[:, :3] *= center
    out[:, 3:6] *= size
    angle = np.arctan2(out[:, 6], out[:, 7]) * yaw
    out[:, 6], out[:, 7] = np.sin(angle), np.cos(angle)
    return out


class TransferProbes(nn.Module):
    """One probe per seen class (``held_out`` class indices): its own point encoder on the box's
    normalised LiDAR points, a centre/size head and a yaw-residual/flip head (``held_out_index``:
    the same indices as a (K,) tensor).
    ``forward(box_points) -> (correction (K, M, 8) in LOCAL_CODE, flip_logit (K, M))``."""

    def __init__(self, channels: int, held_out: tuple[int, ...]):
        super().__init__()
        self.held_out = tuple(held_out)
        self.register_buffer("held_out_index", torch.tensor(self.held_out), persistent=False)
        k = len(self.held_out)
        self.encoders = nn.ModuleList([BoxPointEncoder(channels) for _ in range(k)])
        self.geometry_heads = nn.ModuleList([prediction_head(channels, 6, 0.0) for _ in range(k)])
        self.yaw_heads = nn.ModuleList([prediction_head(channels, 3, [0.0, 1.0, -2.0]) for _ in range(k)])
        with torch.no_grad():
            for head in (*self.geometry_heads, *self.yaw_heads):
                head[-1].weight.mul_(0.01)  # start near the identity correction, like the teacher's heads

    def forward(self, box_points: BoxPoints) -> tuple[torch.Tensor, torch.Tensor]:
        corrections, flips = [], []
        for encoder, geometry, yaw_head in zip(self.encoders, self.geometry_heads, self.yaw_heads):
            feat = encoder(box_points)
            yaw = yaw_head(feat)
            corrections.append(torch.cat([geometry(feat), yaw[:, :2]], dim=1))
            flips.append(yaw[:, 2])
        return torch.stack(corrections), torch.stack(flips)


def ensemble(correction: np.ndarray, flip_prob: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The probes' mean correction (M, 8) and mean flip probability (M,) from their (K, M, 8) and
    (K, M) predictions (the yaw residual averaged as a unit vector)."""
    mean = correction.mean(axis=0)
    norm = np.hypot(mean[:, 6], mean[:, 7])
    mean[:, 6:8] = np.where(norm[:, None] > 1e-9, mean[:, 6:8] / np.maximum(norm, 1e-9)[:, None], [0.0, 1.0])
    return mean, flip_prob.mean(axis=0)


@dataclass
class OutOfFold:
    """Out-of-fold predictions for matched seen-class proposals: ``labels`` (N,) their GT class,
    ``boxes``/``targets`` (N, 7), ``correction`` (N, 8) and ``flip_prob`` (N,) of the probe that
    never saw that class, and the ``extremes`` of the returns around each box for every window of
    :data:`COVER_REACHES`."""

    labels: np.ndarray
    boxes: np.ndarray
    targets: np.ndarray
    correction: np.ndarray
    flip_prob: np.ndarray
    extremes: ReturnExtremes

    FIELDS = ("labels", "boxes", "targets", "correction", "flip_prob")

    @classmethod
    def concat(cls, parts: list["OutOfFold"]) -> "OutOfFold":
        extremes = ReturnExtremes.concat([p.extremes for p in parts], COVER_REACHES)
        if not parts:
            return cls(np.zeros(0, np.int64), np.zeros((0, 7)), np.zeros((0, 7)), np.zeros((0, 8)), np.zeros(0), extremes)
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls.FIELDS), extremes)


def calibrate(oof: OutOfFold, max_log_scale: float, min_pairs: int = MIN_PAIRS,
              max_harm: float = MAX_HARM, vocabulary: Vocabulary = NUSCENES) -> TransferCalibration:
    """Choose the return cover, then the shrinkages and flip threshold of the correction applied on
    top of it, each minimising the class-balanced mean error of the out-of-fold boxes without making
    any held-out class's mean error more than ``max_harm`` (relative) worse than GBS's (module doc;
    the cover has no class-specific part, so every seen class is held out from it). Without any
    held-out class of ``min_pairs`` pairs nothing is validated, and unseen classes get nothing.
    ``oof.labels`` index ``vocabulary``'s classes."""
    classes = vocabulary.classes
    names = [classes[i] for i in oof.labels]
    counts = {c: int(np.sum(oof.labels == i)) for i, c in enumerate(classes)}
    voters = [c for c in classes if counts[c] >= min_pairs]
    if not voters:
        return TransferCalibration(0.0, 0.0, 0.0, 1.0, per_class={})
    cls = np.asarray(names, dtype=object)
    heading = np.array([vocabulary.has_direction(n) for n in names], dtype=bool)

    def per_class_means(err: np.ndarray) -> np.ndarray:
        return np.array([np.nanmean(err[cls == c]) if np.isfinite(err[cls == c]).any() else np.nan for c in voters])

    reference = {k: per_class_means(v) for k, v in box_errors(oof.boxes, oof.targets, names).items()}

    def best(grid, key, make):
        """The setting of least class-balanced mean error among those that make no held-out class
        more than ``max_harm`` worse than GBS (ties: the first, ``grid[0]`` being no change)."""
        ref = reference[key]
        ok_cls = np.isfinite(ref)
        if not ok_cls.any():
            return grid[0]
        errs = [per_class_means(box_errors(make(v), oof.targets, names)[key])[ok_cls] for v in grid]
        harmless = [bool(np.all(e <= ref[ok_cls] * (1 + max_harm) + 1e-12)) for e in errs]
        scores = [float(np.mean(e)) if ok else np.inf for e, ok in zip(errs, harmless)]
        return grid[int(np.argmin(np.round(scores, 9)))]  # first minimum: the smaller change

    shift_grid = [(0.0, 0.0)] + [(m, c) for c in COVER_CAPS for m in COVER_MARGINS]
    margin, cap = best(shift_grid, "center", lambda mc: cover_returns(oof.boxes, oof.extremes, mc[0], mc[1], None))
    top = best([None, *TOP_MARGINS], "scale", lambda t: cover_returns(oof.boxes, oof.extremes, margin, cap, t))
    base = cover_returns(oof.boxes, oof.extremes, margin, cap, top)

    def boxes_with(center=0.0, size=0.0, yaw=0.0, threshold=1.0):
        k = scale_correction(oof.correction, center, size, yaw)
        return apply_correction(base, k, heading & (oof.flip_prob > threshold), max_log_scale)

    center = best(ALPHAS, "center", lambda a: boxes_with(center=a))
    size = best(ALPHAS, "scale", lambda a: boxes_with(size=a))
    combos = [(a, t) for t in reversed(FLIP_THRESHOLDS) for a in ALPHAS]  # no flip, no turn first
    yaw, threshold = best(combos, "yaw", lambda at: boxes_with(yaw=at[0], threshold=at[1]))
    stages = {"gbs": oof.boxes, "cover": base, "full": boxes_with(1.0, 1.0, 1.0, 0.5),
              "calibrated": boxes_with(center, size, yaw, threshold)}
    errors = {k: box_errors(v, oof.targets, names) for k, v in stages.items()}
    per_class = {c: {"pairs": counts[c]} | {key: {s: mean_error(errors[s][key][cls == c]) for s in stages}
                                            for key in ("center", "scale", "yaw")}
                 for c in voters}
    return TransferCalibration(float(center), float(size), float(yaw), float(threshold), float(margin), float(cap),
                               -1.0 if top is None else float(top), per_class)
