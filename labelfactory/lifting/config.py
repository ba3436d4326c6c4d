"""Configuration of the ``gbs`` and ``discovery`` stages.

``GBSConfig.preset`` picks the algorithm and the defaults of the shared knobs:

=====================  ==============================  ====================================
knob                   ``default`` (ours)              ``fnp`` (Find n' Propagate)
=====================  ==============================  ====================================
``score_threshold``    0.05                            0.45 (FnP ``score_thr``)
``size_priors``        ``COMMON_SIZE_PRIORS``          ``NUSCENES_MEAN_SIZES`` (as in FnP)
``keep_empty``         True (score x 0.3)              False (FnP drops them)
``nms_2d_iou``         1.0 = off (detect2d did NMS)    0.4 class-wise per camera (FnP)
``merge_cameras``      True                            False (FnP has no fusion in GBS)
=====================  ==============================  ====================================

A knob given explicitly always wins over the preset's value. The presets' search knobs live in
the sub-sections ``fnp`` (:class:`~labelfactory.lifting.gbs_fnp.FnPParams`), ``search``
(:class:`~labelfactory.lifting.search_params.SearchParams`) and ``ground``
(:class:`~labelfactory.lifting.ground.GroundParams`).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, model_validator

from labelfactory.classes import COMMON_SIZE_PRIORS, NUSCENES_MEAN_SIZES, Vocabulary
from labelfactory.data.sweep_choice import SweepChoice
from labelfactory.lifting.search_params import SearchParams
from labelfactory.lifting.gbs_fnp import FnPParams
from labelfactory.lifting.ground import GroundParams

Size = tuple[float, float, float]

#: Values a preset gives to the shared knobs the user did not set.
PRESET_DEFAULTS: dict[str, dict[str, Any]] = {
    "default": {
        "score_threshold": 0.05,
        "size_priors": dict(COMMON_SIZE_PRIORS),
        "keep_empty": True,
        "nms_2d_iou": 1.0,
        "merge_cameras": True,
    },
    "fnp": {
        "score_threshold": 0.45,
        "size_priors": dict(NUSCENES_MEAN_SIZES),
        "keep_empty": False,
        "nms_2d_iou": 0.4,
        "merge_cameras": False,
    },
}


class GBSConfig(SweepChoice):
    """The ``gbs`` section: lift every 2D detection to a 3D box from LiDAR geometry alone."""

    #: LiDAR clouds read per frame: 1 = the keyframe alone (past sweeps smear moving objects and
    #: do not help static ones: ``bench/sweeps.py``), k = the keyframe and its k - 1 newest past
    #: sweeps (k at most dataset.sweeps). Left out of the cache key at 1.
    sweeps: int = Field(default=1, ge=1, exclude_if=lambda v: v == 1)
    #: the lifting algorithm and its shared defaults: "default" (ours) or "fnp" (Find n' Propagate).
    preset: Literal["default", "fnp"] = "default"
    #: detections scoring below this are not lifted.
    score_threshold: float = Field(0.05, ge=0.0, le=1.0)
    #: class -> (l, w, h) metres: the size prior of each class (common-knowledge figures).
    size_priors: dict[str, Size] = Field(default_factory=lambda: dict(COMMON_SIZE_PRIORS))
    #: keep detections without LiDAR support (geometric box, score x ``empty_score_scale``).
    keep_empty: bool = True
    #: score multiplier of a kept detection without LiDAR support (keep_empty).
    empty_score_scale: float = Field(0.3, ge=0.0, le=1.0)
    #: ``score = score_2d * (1 - geo_weight + geo_weight * score_geo)`` (default preset; fnp keeps
    #: the 2D score as FnP does).
    geo_weight: float = Field(0.5, ge=0.0, le=1.0)
    #: class-wise, per-camera 2D NMS IoU threshold before lifting (>= 1 disables it).
    nms_2d_iou: float = Field(1.0, ge=0.0, le=1.0)
    #: merge same-class proposals of different cameras (BEV IoU above ``merge_bev_iou`` or
    #: centres closer than ``merge_distance`` m; at most one per camera) into one box: the
    #: per-camera box that best explains all their 2D boxes and returns.
    merge_cameras: bool = True
    #: BEV IoU above which same-class proposals of different cameras merge (merge_cameras).
    merge_bev_iou: float = Field(0.1, ge=0.0, le=1.0)
    #: centre distance below which they merge too, metres.
    merge_distance: float = Field(1.0, ge=0.0)
    #: search knobs of the fnp preset.
    fnp: FnPParams = FnPParams()
    #: search knobs of the default preset.
    search: SearchParams = SearchParams()
    #: ground estimation of the LiDAR sweep (ground returns never support a box).
    ground: GroundParams = GroundParams()

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        preset = data.get("preset", "default")
        if preset not in PRESET_DEFAULTS:
            return data  # the Literal check reports it
        out = dict(data)
        for key, value in PRESET_DEFAULTS[preset].items():
            out.setdefault(key, value)
        return out

    def with_vocabulary(self, vocabulary: Vocabulary) -> GBSConfig:
        """This config with ``vocabulary``'s size prior for each of its classes ``size_priors`` lacks
        (``size_priors`` overrides the vocabulary's per class; itself when nothing is missing)."""
        missing = {c: p for c, p in vocabulary.size_priors.items() if c not in self.size_priors}
        return self.model_copy(update={"size_priors": {**self.size_priors, **missing}}) if missing else self

    def prior(self, class_name: str) -> Size:
        """Size prior (l, w, h) of a class; raises ConfigError naming the key when missing."""
        from labelfactory.errors import ConfigError

        if class_name not in self.size_priors:
            raise ConfigError(f"no size prior for class {class_name!r}", where="gbs.size_priors",
                              fix=f"add {class_name} = [l, w, h] (metres) to gbs.size_priors")
        return self.size_priors[class_name]


class DiscoveryConfig(SweepChoice):
    """The ``discovery`` section: class-agnostic, prior-free boxes from multi-scale clustering of
    the non-ground LiDAR returns inside each 2D box's frustum (OP3Det-style)."""

    #: detections scoring below this are not used as prompts.
    score_threshold: float = Field(0.05, ge=0.0, le=1.0)
    #: proximity thresholds (metres) of the clustering scales.
    taus: tuple[float, ...] = (0.2, 0.5, 1.0, 2.0)
    #: a cluster needs at least this many returns.
    min_points: int = Field(3, ge=1)
    #: clustering backend: open3d DBSCAN (``min_points`` as its density) or connected components
    #: of the tau-neighbourhood graph (scipy).
    method: Literal["dbscan", "components"] = "components"
    #: boxes are kept only if their projected IoU with the prompting 2D box exceeds this.
    min_projected_iou: float = Field(0.1, ge=0.0, le=1.0)
    #: clusters larger than this (BEV diagonal, metres) are background (walls, vegetation).
    max_extent: float = Field(20.0, gt=0)
    #: merge across scales and prompts: 3D NMS at this IoU.
    nms_iou: float = Field(0.5, ge=0.0, le=1.0)
    #: at most this many boxes per prompting detection (best objectness first).
    max_per_detection: int = Field(3, ge=1)
    #: objectness = fit_weight * projected IoU + (1 - fit_weight) * fill; ``score = score_2d *
    #: objectness``.
    fit_weight: float = Field(0.5, ge=0.0, le=1.0)
    #: ground estimation of the LiDAR sweep (ground returns are left out of the clustering).
    ground: GroundParams = GroundParams()
    #: returns nearer than this camera depth are ignored.
    min_depth: float = Field(1.0, ge=0)
