"""Knobs of the ``default`` lifting preset's search (the ``gbs.search`` config sub-section).

Used by :mod:`.evidence` (point budget, depth clusters), :mod:`.objective` (visibility model,
weights) and :mod:`.gbs_default` (seeds, refinement); a module of its own so that none of them
imports another for its parameters.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class SearchParams(BaseModel):
    """Knobs of the default search (metres / radians unless stated)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: returns nearer than this camera depth are ignored (sensor housing, ego vehicle).
    min_depth: float = Field(1.0, ge=0)
    #: returns less than this above the ground are ground: never support, only refute.
    ground_tolerance: float = Field(0.2, ge=0)
    #: support returns must be lower than prior height + this above the ground (no canopies).
    max_height_above_prior: float = Field(1.0, ge=0)
    #: geometric seeds: ``depth_sweep_steps`` geometric depths from where the prior box is wholly
    #: in front of the camera to ``max_depth``, x ``sweep_yaws`` yaws in [0, pi); per yaw the best
    #: depth by projected IoU, bisected ``sweep_refine_levels`` times (in log depth).
    max_depth: float = Field(90.0, gt=0)
    depth_sweep_steps: int = Field(12, ge=2)
    sweep_refine_levels: int = Field(3, ge=0)
    sweep_yaws: int = Field(4, ge=1)
    #: the sweep also seeds boxes this fraction nearer and farther than its best depth.
    sweep_spread: float = Field(0.1, ge=0)
    #: point seeds: the ``max_clusters`` largest depth clusters x ``seed_yaws`` yaws (+ the
    #: cluster's L-shape-fit yaw and its perpendicular). Clusters split where sorted depths jump by
    #: more than ``cluster_gap + cluster_gap_rel * depth``.
    seed_yaws: int = Field(4, ge=1)
    max_clusters: int = Field(3, ge=0)
    cluster_gap: float = Field(0.6, gt=0)
    cluster_gap_rel: float = Field(0.04, ge=0)
    #: refinement: the ``top_seeds`` best distinct seeds (within ``seed_margin`` of the best J),
    #: ``refine_rounds`` pattern-search rounds, the first ``prune_after`` on every selected seed,
    #: the rest on each object's best; initial steps below (radial steps are multiplied by
    #: max(1, range / 20 m)). A cross-camera group keeps its best per-camera box, refined for
    #: ``joint_rounds`` more rounds.
    top_seeds: int = Field(3, ge=1)
    seed_margin: float = Field(0.5, ge=0)
    refine_rounds: int = Field(6, ge=0)
    prune_after: int = Field(1, ge=0)
    joint_rounds: int = Field(0, ge=0)
    step_radial: float = Field(0.8, gt=0)
    step_lateral: float = Field(0.4, gt=0)
    step_yaw: float = Field(float(np.pi / 12), gt=0)
    step_scale: float = Field(0.1, gt=0)
    #: per-axis size multipliers of the prior stay in this range.
    scale_range: tuple[float, float] = (0.6, 1.7)
    #: visibility model (:func:`labelfactory.lifting.scoring.visibility_gain`): returns are
    #: expected ``surface_offset`` (+- ``surface_band`` x that) inside the sensor-facing faces.
    surface_sigma: float = Field(0.2, gt=0)
    surface_offset: float = Field(0.2, ge=0)
    surface_band: float = Field(0.5, ge=0, le=1)
    inside_floor: float = Field(0.5, ge=0)
    through_weight: float = Field(0.5, ge=0)
    occluder_weight: float = Field(0.5, ge=0)
    #: ground returns are tested against the box raised by this much (ground clearance).
    clearance: float = Field(0.3, ge=0)
    #: objective weights: projected IoU, point gain / (support weight + support_prior), size
    #: prior ``sum(log(scale)^2)``.
    iou_weight: float = Field(1.0, ge=0)
    fit_weight: float = Field(1.0, ge=0)
    size_weight: float = Field(1.0, ge=0)
    support_prior: float = Field(5.0, gt=0)
    #: support within this margin of the final box counts as inside (reported ``num_support``).
    inside_margin: float = Field(0.15, ge=0)
    #: point budget per detection: one point per ``voxel`` cell, at most ``max_points`` support
    #: and ``max_ground_points`` ground returns.
    voxel: float = Field(0.1, gt=0)
    max_points: int = Field(64, ge=1)
    max_ground_points: int = Field(32, ge=1)
    #: exploratory moves are ranked by an estimate of ``J`` from at most this many support and
    #: ground returns per object (``Objective.cheap``); accepted moves use the exact ``J``.
    lite_points: int = Field(24, ge=1)
    lite_ground_points: int = Field(8, ge=0)
    #: rank the seeds by that estimate too (the selected ones are then scored exactly).
    cheap_selection: bool = True
