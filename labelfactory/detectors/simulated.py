"""A simulated open-vocabulary 2D detector: projected GT boxes corrupted by an explicit noise model.

This is **not a detector**. It stands in for one where no open-vocabulary model is available, so
the lifting stages downstream can be developed and measured end to end. It reads the frame's GT
boxes of *every* prompted class (seen and unseen alike, exactly like a real OV detector that is
given the names), so its output is tagged ``simulated`` in the shard metadata and every report
built on it must say so.

Noise model, per camera of a frame (all knobs in :class:`SimulatedConfig`):

1. **Candidates.** Each GT box of a prompted class is projected with
   :func:`~labelfactory.geometry.projection.box_to_image_rect`; boxes with a valid rectangle
   ``r_i`` (image-clipped, near-plane-clipped) are candidates.
2. **Difficulty** ``d_i >= 0`` from three causes:

   * occlusion ``o_i`` in [0, 1]: fraction of ``r_i`` covered by the rectangles of boxes whose
     centre is nearer the camera (camera-frame depth), estimated on a
     :data:`OCCLUSION_GRID` x :data:`OCCLUSION_GRID` grid of cell midpoints;
   * distance ``D_i``: metres from the camera centre to the box centre;
   * pixel size ``s_i = sqrt(area(r_i))``;

   ``d_i = occlusion_weight * o_i + distance_weight * (D_i / distance_ref_m)^2
   + small_weight * max(0, log2(small_ref_px / s_i))``.
3. **Misses.** ``P(miss_i) = miss_base + (1 - miss_base) * (1 - exp(-d_i))``: easy objects are
   missed at ``miss_base``, hard ones approach certain misses.
4. **Jitter** proportional to size: each edge moves by ``N(0, (jitter * extent)^2)``, x edges
   with the rectangle's width, y edges with its height.
5. **Class confusion.** With probability ``confusion_rate`` a detection takes a class drawn
   uniformly from :data:`CONFUSABLE` of its true class (restricted to prompted classes).
6. **Scores** ``~ Beta`` with mean ``mu_i = score_hard + (score_easy - score_hard) * exp(-d_i)``
   and concentration ``score_concentration`` (``a = mu k``, ``b = (1 - mu) k``): easy objects
   score higher.
7. **False positives**, ``Poisson(fp_per_image)`` per camera: a fraction ``fp_near_fraction`` sit
   near a real object (centre offset ``N(0, 0.5 extent)``, size x ``LogNormal(0, 0.4)``: parts,
   duplicates, neighbours), the rest on background (uniform centre, ``sqrt(area)`` log-uniform in
   ``[fp_min_px, fp_max_frac * min(W, H)]``, aspect ``LogNormal(0, 0.5)``); class uniform over the
   prompted classes; score ``~ Beta(fp_score_a, fp_score_b)``.

Everything is deterministic: camera ``c`` of frame ``f`` draws from
``numpy.random.default_rng([seed, stable_hash64(f), stable_hash64(c)])``, independent of shard
layout, worker and Python's hash seed. With every rate and weight at zero
(:meth:`SimulatedConfig.noise_free`) the output is exactly the projected GT rectangles.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labelfactory.data.frame import Camera, Frame
from labelfactory.detectors.base import Detections2D, stable_hash64
from labelfactory.detectors.registry import Backend
from labelfactory.geometry.boxes import transform_points
from labelfactory.geometry.projection import box_to_image_rect

#: Classes an open-vocabulary detector plausibly mixes up, per true class.
CONFUSABLE: dict[str, tuple[str, ...]] = {
    "car": ("truck",),
    "truck": ("car", "bus", "trailer", "construction_vehicle"),
    "bus": ("truck",),
    "trailer": ("truck",),
    "construction_vehicle": ("truck",),
    "pedestrian": ("bicycle",),
    "motorcycle": ("bicycle",),
    "bicycle": ("motorcycle",),
    "traffic_cone": ("barrier",),
    "barrier": ("traffic_cone",),
}

#: Grid resolution of the occlusion estimate (cells per side): error <= ~2 / OCCLUSION_GRID.
OCCLUSION_GRID = 16

VERSION = "1"


class SimulatedConfig(BaseModel):
    """Knobs of the noise model (see the module docstring for the formulas)."""

    model_config = ConfigDict(extra="forbid")

    #: seed of the noise draws (each camera of each frame draws from its own stream of it).
    seed: int = 0
    miss_base: float = Field(0.05, ge=0.0, le=1.0, description="miss probability of an easy object")
    occlusion_weight: float = Field(2.5, ge=0.0, description="difficulty of a fully occluded object")
    distance_weight: float = Field(1.0, ge=0.0, description="difficulty at distance_ref_m")
    #: metres at which distance adds ``distance_weight`` to the difficulty.
    distance_ref_m: float = Field(60.0, gt=0.0)
    small_weight: float = Field(0.7, ge=0.0, description="difficulty per halving of size below small_ref_px")
    small_ref_px: float = Field(32.0, gt=0.0, description="sqrt(area) below which objects get harder")
    jitter: float = Field(0.05, ge=0.0, description="edge noise std as a fraction of the box extent")
    #: probability a detection takes a confusable class (:data:`CONFUSABLE`) instead of its own.
    confusion_rate: float = Field(0.05, ge=0.0, le=1.0)
    score_easy: float = Field(0.8, gt=0.0, lt=1.0, description="mean score of an easy object")
    score_hard: float = Field(0.3, gt=0.0, lt=1.0, description="mean score as difficulty grows")
    score_concentration: float = Field(12.0, gt=0.0, description="Beta concentration a + b")
    fp_per_image: float = Field(1.5, ge=0.0, description="mean false positives per camera image")
    #: fraction of the false positives placed near a real object (parts, duplicates, neighbours).
    fp_near_fraction: float = Field(0.5, ge=0.0, le=1.0)
    #: smallest sqrt(area) of a background false positive, pixels.
    fp_min_px: float = Field(12.0, gt=0.0)
    #: largest sqrt(area) of a background false positive, as a fraction of min(image width, height).
    fp_max_frac: float = Field(0.3, gt=0.0, le=1.0)
    #: false-positive scores ~ Beta(fp_score_a, fp_score_b): its a.
    fp_score_a: float = Field(2.0, gt=0.0)
    #: false-positive scores ~ Beta(fp_score_a, fp_score_b): its b.
    fp_score_b: float = Field(8.0, gt=0.0)

    @classmethod
    def noise_free(cls, seed: int = 0) -> "SimulatedConfig":
        """Every object detected with its exact projected rectangle, true class, no false positives."""
        return cls(seed=seed, miss_base=0.0, occlusion_weight=0.0, distance_weight=0.0, small_weight=0.0,
                   jitter=0.0, confusion_rate=0.0, fp_per_image=0.0)


def occlusion_fraction(rects: np.ndarray, depth: np.ndarray, grid: int = OCCLUSION_GRID) -> np.ndarray:
    """Fraction of each rectangle covered by the union of the rectangles of nearer objects.

    ``rects`` (N, 4) ``x1, y1, x2, y2`` px; ``depth`` (N,) camera-frame depth of each object, m.
    Estimated on a ``grid x grid`` lattice of cell midpoints per rectangle. Returns (N,) in [0, 1].
    """
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
    n = rects.shape[0]
    if n == 0:
        return np.zeros(0)
    t = (np.arange(grid) + 0.5) / grid
    xs = rects[:, 0:1] + t * (rects[:, 2:3] - rects[:, 0:1])  # (N, G)
    ys = rects[:, 1:2] + t * (rects[:, 3:4] - rects[:, 1:2])
    px = np.repeat(xs, grid, axis=1)[:, :, None]  # (N, G*G, 1)
    py = np.tile(ys, (1, grid))[:, :, None]
    inside = (px >= rects[:, 0]) & (px <= rects[:, 2]) & (py >= rects[:, 1]) & (py <= rects[:, 3])  # (N, S, N)
    depth = np.asarray(depth, dtype=np.float64)
    nearer = depth[None, :] < depth[:, None]  # [i, j]: j is nearer than i
    return (inside & nearer[:, None, :]).any(axis=2).mean(axis=1)


def difficulty(occlusion: np.ndarray, distance: np.ndarray, size_px: np.ndarray, cfg: SimulatedConfig) -> np.ndarray:
    """``d_i`` of the module docstring. All inputs (N,); returns (N,) >= 0."""
    small = np.maximum(0.0, np.log2(cfg.small_ref_px / np.maximum(size_px, 1e-6)))
    return (cfg.occlusion_weight * occlusion + cfg.distance_weight * (distance / cfg.distance_ref_m) ** 2
            + cfg.small_weight * small)


def _beta(rng: np.random.Generator, mean: np.ndarray, concentration: float) -> np.ndarray:
    mean = np.clip(mean, 1e-3, 1 - 1e-3)
    return rng.beta(mean * concentration, (1.0 - mean) * concentration)


def simulate_camera(
    camera: Camera,
    boxes: np.ndarray,
    classes: np.ndarray,
    prompted: tuple[str, ...],
    cfg: SimulatedConfig,
    rng: np.random.Generator,
) -> Detections2D:
    """Simulated detections of one camera from GT ``boxes`` (N, 7) with ``classes`` (N,)."""
    prompted_set = set(prompted)
    keep = np.array([c in prompted_set for c in classes], dtype=bool)
    boxes, classes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)[keep], np.asarray(classes, dtype=object)[keep]
    rects, valid = box_to_image_rect(boxes, camera.K, camera.lidar2cam, camera.width, camera.height)
    rects, classes = rects[valid], classes[valid]
    centres = transform_points(boxes[valid, :3], camera.lidar2cam)  # (M, 3) camera frame
    extent = rects[:, 2:] - rects[:, :2]  # (M, 2) w, h px
    d = difficulty(occlusion_fraction(rects, centres[:, 2]), np.linalg.norm(centres, axis=1),
                   np.sqrt(extent[:, 0] * extent[:, 1]), cfg)

    visible = rects
    p_miss = cfg.miss_base + (1.0 - cfg.miss_base) * (1.0 - np.exp(-d))
    hit = rng.random(len(rects)) >= p_miss
    rects, classes, extent, d = rects[hit], classes[hit].copy(), extent[hit], d[hit]

    noisy = rects + rng.normal(size=rects.shape) * cfg.jitter * np.concatenate([extent, extent], axis=1)
    noisy = np.concatenate([np.minimum(noisy[:, :2], noisy[:, 2:]), np.maximum(noisy[:, :2], noisy[:, 2:])], axis=1)

    confuse = rng.random(len(classes)) < cfg.confusion_rate
    for i in np.flatnonzero(confuse):
        options = [c for c in CONFUSABLE.get(classes[i], ()) if c in prompted_set]
        if options:
            classes[i] = options[rng.integers(len(options))]
    scores = _beta(rng, cfg.score_hard + (cfg.score_easy - cfg.score_hard) * np.exp(-d), cfg.score_concentration)

    fp = _false_positives(camera, visible, prompted, cfg, rng)
    return Detections2D.concat([Detections2D.for_camera(camera.name, noisy, scores, classes), fp])


def _false_positives(camera: Camera, rects: np.ndarray, prompted: tuple[str, ...], cfg: SimulatedConfig,
                     rng: np.random.Generator) -> Detections2D:
    """Step 7 of the module docstring; ``rects`` (M, 4) are the camera's visible objects."""
    n = int(rng.poisson(cfg.fp_per_image)) if cfg.fp_per_image > 0 else 0
    if n == 0:
        return Detections2D.empty()
    near = rng.random(n) < cfg.fp_near_fraction if len(rects) else np.zeros(n, dtype=bool)
    W, H = float(camera.width), float(camera.height)
    lo, hi = np.log(cfg.fp_min_px), np.log(max(cfg.fp_max_frac * min(W, H), cfg.fp_min_px * 1.01))
    side = np.exp(rng.uniform(lo, hi, n))
    aspect = np.exp(rng.normal(0.0, 0.5, n))
    wh = np.stack([side * np.sqrt(aspect), side / np.sqrt(aspect)], axis=1)  # (n, 2)
    centre = rng.uniform([0.0, 0.0], [W, H], size=(n, 2))
    if near.any():
        src = rects[rng.integers(len(rects), size=int(near.sum()))]
        src_wh = src[:, 2:] - src[:, :2]
        centre[near] = (src[:, :2] + src[:, 2:]) / 2 + rng.normal(size=src_wh.shape) * 0.5 * src_wh
        wh[near] = src_wh * np.exp(rng.normal(0.0, 0.4, size=(int(near.sum()), 1)))
    boxes = np.concatenate([centre - wh / 2, centre + wh / 2], axis=1)
    classes = np.asarray(prompted, dtype=object)[rng.integers(len(prompted), size=n)]
    scores = rng.beta(cfg.fp_score_a, cfg.fp_score_b, n)
    return Detections2D.for_camera(camera.name, boxes, scores, classes)


class SimulatedDetector:
    """:class:`~labelfactory.detectors.base.Detector2D` over the frame's GT (see module docstring)."""

    name = "simulated"
    apply_nms = True

    def __init__(self, cfg: SimulatedConfig, classes: tuple[str, ...]):
        self.cfg = cfg
        self.classes = tuple(classes)
        self.version = version_of(cfg)

    def detect(self, frame: Frame) -> Detections2D:
        frame_key = stable_hash64(frame.frame_id)
        parts = []
        for cam in frame.cameras:
            rng = np.random.default_rng([self.cfg.seed, frame_key, stable_hash64(cam.name)])
            parts.append(simulate_camera(cam, frame.gt.boxes, frame.gt.classes, self.classes, self.cfg, rng))
        return Detections2D.concat(parts)


def version_of(cfg: SimulatedConfig) -> str:
    """``"<module version>:<12 hex of the noise knobs>"``, so different noise never shares a version."""
    knobs = json.dumps(cfg.model_dump(), sort_keys=True).encode()
    return f"{VERSION}:{hashlib.sha256(knobs).hexdigest()[:12]}"


def metadata(cfg: SimulatedConfig) -> dict[str, str]:
    return {
        "detector": "simulated",
        "simulated": "true",
        "detector_note": "SIMULATED detections: projected GT boxes (seen and unseen classes) with a synthetic noise "
                         "model, not the output of a real detector",
        "simulated_noise": json.dumps(cfg.model_dump(), sort_keys=True),
    }


def _build(section, classes: tuple[str, ...], config) -> SimulatedDetector:
    return SimulatedDetector(section.simulated, classes)


BACKEND = Backend("simulated", _build, lambda section: metadata(section.simulated), SimulatedConfig)
