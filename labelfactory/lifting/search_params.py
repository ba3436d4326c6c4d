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
    #: geometric depths of the depth-sweep seeds.
    depth_sweep_steps: int = Field(12, ge=2)
    #: bisections (in log depth) of the best sweep depth per yaw.
    sweep_refine_levels: int = Field(3, ge=0)
    #: yaws in [0, pi) of the depth sweep.
    sweep_yaws: int = Field(4, ge=1)
    #: the sweep also seeds boxes this fraction nearer and farther than its best depth.
    sweep_spread: float = Field(0.1, ge=0)
    #: point seeds: the ``max_clusters`` largest depth clusters x ``seed_yaws`` yaws (+ the
    #: cluster's L-shape-fit yaw and its perpendicular). Clusters split where sorted depths jump by
    #: more than ``cluster_gap + cluster_gap_rel * depth``.
    seed_yaws: int = Field(4, ge=1)
    #: largest depth clusters of the support used as point seeds (0 = no point seeds).
    max_clusters: int = Field(3, ge=0)
    #: depth clusters split where sorted depths jump by more than cluster_gap + cluster_gap_rel x depth,
    #: metres.
    cluster_gap: float = Field(0.6, gt=0)
    #: the depth-proportional part of that gap (metres per metre of depth).
    cluster_gap_rel: float = Field(0.04, ge=0)
    #: refinement: the ``top_seeds`` best distinct seeds (within ``seed_margin`` of the best J),
    #: ``refine_rounds`` pattern-search rounds, the first ``prune_after`` on every selected seed,
    #: the rest on each object's best; initial steps below (radial steps are multiplied by
    #: max(1, range / 20 m)). A cross-camera group keeps its best per-camera box, refined for
    #: ``joint_rounds`` more rounds.
    top_seeds: int = Field(3, ge=1)
    #: a seed is selectable when its objective J is within this of the object's best seed.
    seed_margin: float = Field(0.5, ge=0)
    #: pattern-search rounds of the refinement (more: tighter boxes, slower).
    refine_rounds: int = Field(6, ge=0)
    #: rounds run on every selected seed before only each object's best goes on.
    prune_after: int = Field(1, ge=0)
    #: extra rounds refining a cross-camera group's winning box under the joint objective.
    joint_rounds: int = Field(0, ge=0)
    #: initial radial step of the pattern search, metres (x max(1, range / 20 m)).
    step_radial: float = Field(0.8, gt=0)
    #: initial lateral step, metres.
    step_lateral: float = Field(0.4, gt=0)
    #: initial yaw step, radians.
    step_yaw: float = Field(float(np.pi / 12), gt=0)
    #: initial step of the per-axis size multipliers.
    step_scale: float = Field(0.1, gt=0)
    #: per-axis size multipliers of the prior stay in this range.
    scale_range: tuple[float, float] = (0.6, 1.7)
    #: visibility model (:func:`labelfactory.lifting.scoring.visibility_gain`): returns are
    #: expected ``surface_offset`` (+- ``surface_band`` x that) inside the sensor-facing faces.
    surface_sigma: float = Field(0.2, gt=0)
    #: depth inside the sensor-facing face where object returns are expected, metres (at most half of min(l,
    #: w)).
    surface_offset: float = Field(0.2, ge=0)
    #: returns within this fraction of that depth of it count as fully on the surface.
    surface_band: float = Field(0.5, ge=0, le=1)
    #: a return deep inside the box scores at worst -inside_floor (the box sticks out in front of it).
    inside_floor: float = Field(0.5, ge=0)
    #: penalty of a return seen through the box (its ray crosses the box first).
    through_weight: float = Field(0.5, ge=0)
    #: penalty of a return more than surface_sigma in front of the box on a ray into it (an occluder).
    occluder_weight: float = Field(0.5, ge=0)
    #: ground returns are tested against the box raised by this much (ground clearance).
    clearance: float = Field(0.3, ge=0)
    #: objective weights: projected IoU, point gain / (support weight + support_prior), size
    #: prior ``sum(log(scale)^2)``.
    iou_weight: float = Field(1.0, ge=0)
    #: weight of the point term (visibility gain / (support weight + support_prior)) in J.
    fit_weight: float = Field(1.0, ge=0)
    #: weight of the size-prior penalty sum(log(scale)^2) in J.
    size_weight: float = Field(1.0, ge=0)
    #: pseudo-count added to the support weight, so few returns cannot give a full point term.
    support_prior: float = Field(5.0, gt=0)
    #: support within this margin of the final box counts as inside (reported ``num_support``).
    inside_margin: float = Field(0.15, ge=0)
    #: point budget per detection: one point per ``voxel`` cell, at most ``max_points`` support
    #: and ``max_ground_points`` ground returns.
    voxel: float = Field(0.1, gt=0)
    #: support returns kept per detection (one per voxel cell).
    max_points: int = Field(64, ge=1)
    #: ground returns kept per detection (one per voxel cell).
    max_ground_points: int = Field(32, ge=1)
    #: exploratory moves are ranked by an estimate of ``J`` from at most this many support and
    #: ground returns per object (``Objective.cheap``); accepted moves use the exact ``J``.
    lite_points: int = Field(24, ge=1)
    #: ground returns in that estimate.
    lite_ground_points: int = Field(8, ge=0)
    #: rank the seeds by that estimate too (the selected ones are then scored exactly).
    cheap_selection: bool = True
