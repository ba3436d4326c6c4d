"""Our Greedy Box Seeker: ground-aware, visibility-checked, coarse-to-fine box search.

It fixes the weaknesses of FnP's GBS listed in ``algorithms.md`` §1.8 / §2:

* **ground** (:mod:`labelfactory.lifting.ground`): returns less than ``ground_tolerance`` above
  the estimated ground never support a box (they can only refute one), and every candidate rests
  on the ground (``z = ground(x, y) + h / 2``);
* **visibility** (:func:`labelfactory.lifting.scoring.visibility_gain`): a return supports a box
  when it lies on the box's sensor-facing surface (``surface_offset`` inside it: annotated boxes
  enclose mirrors, limbs, rounded bodies), and refutes it when it lies deep inside, is seen
  *through* the box, or sits in front of it on a ray that continues into it (a 2D detection sees
  its object as the front-most surface in its box);
* **shared returns**: a return inside k 2D boxes of its camera counts 1/k, so neighbours with
  overlapping boxes (rows of barriers, groups of pedestrians) do not claim each other's returns;
* **search**: seeds from (a) a depth x yaw sweep along the ray through the 2D box centre scored by
  the projected IoU alone (a far object between scan lines still gets a box) and (b) the largest
  depth clusters of the support, placed by an L-shape rule (sensor-facing faces on the cluster's
  extremes) for a few yaws and the cluster's L-shape-fit yaw (closeness criterion). The best distinct seeds
  are refined by a batched pattern search over (radial, lateral, yaw, l, w, h scales) with
  halving steps; all detections of a camera are searched together;
* **objective** ``J = w_iou IoU + w_fit sum(w_p gain_p) / (sum w_p + support_prior) - w_size
  sum(log(scale)^2)`` with the IoU of the box's image rectangle (silhouette clipped to the image)
  and the 2D box;
* **cross-camera merging** (:mod:`labelfactory.lifting.merge`): same-class boxes of different
  cameras that overlap are refitted as one object (IoU averaged over both 2D boxes, union of the
  returns);
* **heading**: LiDAR geometry fixes yaw only modulo pi (a box and its half-turn are the same
  box); the heading over the full turn is the one closer to the ego's forward direction (most
  traffic moves along the ego's road axis: right for same-direction traffic, off by pi for
  oncoming traffic - which 3D IoU and centre distance do not see, nuScenes' AOE does);
* **empty detections**: a detection without support keeps its geometric box, its score scaled
  by ``empty_score_scale`` (``keep_empty=False`` drops it instead);
* **score** ``= score_2d * (1 - geo_weight + geo_weight * score_geo)``, ``score_geo = (IoU +
  g / (g + support_prior)) / 2`` with ``g`` the positive visibility gain of the winner.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labelfactory.data.frame import Camera
from labelfactory.geometry.boxes import normalize_yaw
from labelfactory.geometry.iou import iou_2d_paired
from labelfactory.lifting.frustum import CameraView, camera_centre, pixel_rays
from labelfactory.lifting.ground import GroundModel
from labelfactory.lifting.scoring import inside, projected_rects, visibility_gain


class SearchParams(BaseModel):
    """Knobs of the default search (metres / radians unless stated)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: returns nearer than this camera depth are ignored (sensor housing, ego vehicle).
    min_depth: float = Field(1.0, ge=0)
    #: returns less than this above the ground are ground: never support, only refute.
    ground_tolerance: float = Field(0.2, ge=0)
    #: support returns must be lower than prior height + this above the ground (no canopies).
    max_height_above_prior: float = Field(1.0, ge=0)
    #: geometric seeds: ``depth_sweep_steps`` geometric depths in ``[min_depth, max_depth]`` x
    #: ``sweep_yaws`` yaws in [0, pi), best projected IoU per yaw.
    max_depth: float = Field(90.0, gt=0)
    depth_sweep_steps: int = Field(40, ge=2)
    sweep_yaws: int = Field(4, ge=1)
    #: point seeds: the ``max_clusters`` largest depth clusters x ``seed_yaws`` yaws (+ the
    #: cluster's L-shape-fit yaw and its perpendicular). Clusters split where sorted depths jump by more than
    #: ``cluster_gap + cluster_gap_rel * depth``.
    seed_yaws: int = Field(4, ge=1)
    max_clusters: int = Field(3, ge=0)
    cluster_gap: float = Field(0.6, gt=0)
    cluster_gap_rel: float = Field(0.04, ge=0)
    #: refinement: the ``top_seeds`` best distinct seeds (within ``seed_margin`` of the best J),
    #: ``refine_rounds`` pattern-search rounds
    #: with initial steps (radial steps are multiplied by max(1, range / 20 m)).
    top_seeds: int = Field(3, ge=1)
    seed_margin: float = Field(0.5, ge=0)
    refine_rounds: int = Field(6, ge=0)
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


@dataclass
class View:
    """One (camera, 2D box) constraint of an object; ``rect`` (4,) pixels, clipped to the image."""

    camera: Camera
    rect: np.ndarray


@dataclass
class Evidence:
    """Everything the objective needs for one object.

    ``support`` (n, 3): non-ground in-frustum returns (the object's, and possibly occluders' or
    background's) with ``support_weight`` (n,); ``ground_pts`` (g, 3): in-frustum ground returns;
    ``clusters``: row indices into ``support`` of its depth clusters, largest first; ``prior``
    (3,) the class size (l, w, h).
    """

    views: list[View]
    prior: np.ndarray
    support: np.ndarray
    support_weight: np.ndarray
    ground_pts: np.ndarray
    clusters: list[np.ndarray] = field(default_factory=list)

    def merged(self, other: "Evidence") -> "Evidence":
        """Evidence of the same object seen in two cameras (views and points united)."""
        support, idx = np.unique(np.concatenate([self.support, other.support]), axis=0, return_index=True)
        weight = np.concatenate([self.support_weight, other.support_weight])[idx]
        ground_pts = np.concatenate([self.ground_pts, other.ground_pts])
        ground_pts = np.unique(ground_pts, axis=0) if ground_pts.shape[0] else ground_pts
        return Evidence(self.views + other.views, self.prior, support, weight, ground_pts)


@dataclass(frozen=True)
class DefaultResult:
    """Best box of one object: ``box`` (7,) (yaw still modulo pi), objective ``J``, its projected
    ``iou`` (mean over views), ``n_in`` support returns inside (``inside_margin``),
    ``n_surface`` returns on its visible surface, ``score_geo`` in [0, 1]."""

    box: np.ndarray
    objective: float
    iou: float
    n_in: int
    n_surface: int
    score_geo: float


def voxel_subsample(points: np.ndarray, voxel: float, limit: int) -> np.ndarray:
    """Row indices of a deterministic spatial subsample of ``points`` (n, 3): the first point of
    every ``voxel``-metre cell, then at most ``limit`` of those, evenly spaced in cell order."""
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    cells = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    first = np.sort(first)
    if first.size > limit:
        first = first[np.linspace(0, first.size - 1, limit).astype(np.int64)]
    return first


def depth_clusters(depth: np.ndarray, params: SearchParams) -> list[np.ndarray]:
    """1D clusters of camera depths ``(n,)``: split where consecutive sorted depths differ by more
    than ``cluster_gap + cluster_gap_rel * depth``. Returns index arrays, nearest cluster first."""
    if depth.size == 0:
        return []
    order = np.argsort(depth, kind="stable")
    d = depth[order]
    cuts = np.flatnonzero(np.diff(d) > params.cluster_gap + params.cluster_gap_rel * d[:-1]) + 1
    return np.split(order, cuts)


def gather_evidence(
    view: CameraView,
    rect: np.ndarray,
    prior: np.ndarray,
    height: np.ndarray,
    params: SearchParams,
    share: np.ndarray | None = None,
) -> Evidence:
    """Frustum returns of one detection, split into support / ground sets and depth clusters.

    ``height`` (Q,): height above ground of every point of ``view``; ``share`` (Q,): how many
    detections of this camera contain each point's pixel (a return in k boxes counts 1/k as
    support: neighbours with overlapping boxes do not double-count each other's returns).
    """
    mask = view.in_rect(rect)
    hag = height[mask]
    pts = view.xyz[mask]
    depth = view.depth[mask]
    near_ok = depth >= params.min_depth
    support = (hag >= params.ground_tolerance) & (hag <= prior[2] + params.max_height_above_prior) & near_ok
    is_ground = (hag < params.ground_tolerance) & near_ok
    weight = np.ones(pts.shape[0]) if share is None else 1.0 / np.maximum(share[mask], 1)
    keep = voxel_subsample(pts[support], params.voxel, params.max_points)
    sup_pts, sup_depth, sup_w = pts[support][keep], depth[support][keep], weight[support][keep]
    clusters = sorted(depth_clusters(sup_depth, params), key=lambda c: -c.size)
    ground_pts = pts[is_ground][voxel_subsample(pts[is_ground], params.voxel, params.max_ground_points)]
    view_ = View(view.camera, np.asarray(rect, dtype=np.float64))
    return Evidence([view_], np.asarray(prior, dtype=np.float64), sup_pts, sup_w, ground_pts, clusters)


def _pad(arrays: list[np.ndarray], weights: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack point sets (n_i, 3) into (N, P, 3) with weights (N, P); padding has weight 0."""
    width = max(1, max(a.shape[0] for a in arrays))
    pts = np.zeros((len(arrays), width, 3))
    w = np.zeros((len(arrays), width))
    for i, (a, wa) in enumerate(zip(arrays, weights)):
        pts[i, : a.shape[0]] = a
        w[i, : a.shape[0]] = wa
    return pts, w


class Objective:
    """Vectorised objective ``J`` of candidate boxes, each owned by one of several objects.

    ``J = w_iou * IoU + w_fit * sum_p w_p gain_p / (sum_p w_p + support_prior) - w_size * size``:
    the IoU of the box's image rectangle with its object's 2D box(es) (mean over views), the
    visibility gain of the object's support returns (:func:`scoring.visibility_gain`; ground
    returns, tested against the box raised by ``clearance``, can only refute), and the squared
    log deviation of the size from the prior. Candidates are scored in chunks of at most
    ``chunk x 64`` candidate-point pairs, grouped by their owner's point count (the per-object
    point sets are padded only to the largest of their chunk).
    """

    chunk = 2048

    def __init__(self, evidences: list[Evidence], ground: GroundModel, params: SearchParams):
        self.evs, self.ground, self.p = evidences, ground, params
        self.priors = np.stack([ev.prior for ev in evidences])
        self.support, self.support_w = _pad([ev.support for ev in evidences], [ev.support_weight for ev in evidences])
        self.ground_pts, self.ground_w = _pad([ev.ground_pts for ev in evidences],
                                              [np.ones(ev.ground_pts.shape[0]) for ev in evidences])
        self.norm = self.support_w.sum(axis=1) + params.support_prior
        self.n_support = np.array([ev.support.shape[0] for ev in evidences])
        self.n_ground = np.array([ev.ground_pts.shape[0] for ev in evidences])
        # Views grouped by camera: camera name -> (camera, owners, rects).
        self.cameras: dict[str, tuple[Camera, list[int], list[np.ndarray]]] = {}
        for k, ev in enumerate(evidences):
            for v in ev.views:
                entry = self.cameras.setdefault(v.camera.name, (v.camera, [], []))
                entry[1].append(k)
                entry[2].append(v.rect)
        self.n_views = np.array([len(ev.views) for ev in evidences], dtype=np.float64)

    def place(self, owner: np.ndarray, xy: np.ndarray, yaw: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
        """Boxes (M, 7) resting on the ground from BEV centres (M, 2), yaws (M,) and per-axis
        scales (M, 3) of their owner's prior (None: the prior)."""
        boxes = np.empty((xy.shape[0], 7))
        boxes[:, :2] = xy
        boxes[:, 3:6] = self.priors[owner] * (1.0 if scale is None else scale)
        boxes[:, 2] = self.ground.height_at(xy) + boxes[:, 5] / 2.0
        boxes[:, 6] = yaw
        return boxes

    def iou(self, owner: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Projected IoU with the owner's 2D boxes, averaged over its views, (M,)."""
        total = np.zeros(boxes.shape[0])
        for camera, owners, rects in self.cameras.values():
            table = np.full((len(self.evs), 4), np.nan)
            table[owners] = rects
            sel = np.flatnonzero(np.isfinite(table[owner, 0]))
            if sel.size == 0:
                continue
            r, valid = projected_rects(boxes[sel], camera)
            total[sel] += np.where(valid, iou_2d_paired(r, table[owner[sel]]), 0.0)
        return total / self.n_views[owner]

    def terms(self, owner: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(IoU, weighted point gain, surface-return count), each (M,)."""
        p = self.p
        gain = np.zeros(boxes.shape[0])
        surface = np.zeros(boxes.shape[0])
        raised = boxes.copy()
        raised[:, 2] += p.clearance / 2.0
        raised[:, 5] = np.maximum(raised[:, 5] - p.clearance, 0.05)
        for sel, width in self._chunks(owner, self.n_support):
            o = owner[sel]
            g, surf = visibility_gain(self.support[o, :width], boxes[sel], p.surface_sigma, p.surface_offset,
                                      p.inside_floor, p.through_weight, p.occluder_weight, p.surface_band)
            w = self.support_w[o, :width]
            gain[sel] += (g * w).sum(axis=1)
            surface[sel] = (surf & (w > 0)).sum(axis=1)
        for sel, width in self._chunks(owner, self.n_ground):
            o = owner[sel]
            g, _ = visibility_gain(self.ground_pts[o, :width], raised[sel], p.surface_sigma, p.surface_offset,
                                   p.inside_floor, p.through_weight)
            gain[sel] += (np.minimum(g, 0.0) * self.ground_w[o, :width]).sum(axis=1)
        return self.iou(owner, boxes), gain, surface

    def _chunks(self, owner: np.ndarray, counts: np.ndarray):
        """Candidate index chunks grouped by their owner's point count (padding stays small):
        yields (indices, points to use)."""
        order = np.argsort(counts[owner], kind="stable")
        sorted_counts = np.maximum(counts[owner[order]], 1)
        budget = self.chunk * 64
        start = 0
        while start < order.size:
            span = np.arange(1, order.size - start + 1)
            fits = span * sorted_counts[start:] <= budget
            stop = start + max(1, int(np.count_nonzero(fits)))  # cost grows with stop: a prefix fits
            width = int(counts[owner[order[stop - 1]]])
            if width > 0:
                yield order[start:stop], width
            start = stop

    def __call__(self, owner: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        iou, gain, _ = self.terms(owner, boxes)
        p = self.p
        size = (np.log(boxes[:, 3:6] / self.priors[owner]) ** 2).sum(axis=1)
        return p.iou_weight * iou + p.fit_weight * gain / self.norm[owner] - p.size_weight * size


def _yaw_grid(num: int) -> np.ndarray:
    return np.arange(num) * (np.pi / num)


def sweep_seeds(obj: Objective, params: SearchParams) -> tuple[np.ndarray, np.ndarray]:
    """Geometric seeds of every object: boxes of prior size on the ray through the centre of its
    first 2D box at ``depth_sweep_steps`` depths x ``sweep_yaws`` yaws; per yaw the depth with
    the best projected IoU. Returns (owner (S,), boxes (S, 7))."""
    depths = np.geomspace(params.min_depth, params.max_depth, params.depth_sweep_steps)
    yaws = _yaw_grid(params.sweep_yaws)
    d, y = (a.reshape(-1) for a in np.meshgrid(depths, yaws, indexing="ij"))
    owners, xys = [], []
    for k, ev in enumerate(obj.evs):
        v = ev.views[0]
        centre = np.array([[(v.rect[0] + v.rect[2]) / 2.0, (v.rect[1] + v.rect[3]) / 2.0]])
        ray = pixel_rays(centre, v.camera)[0]
        xys.append(camera_centre(v.camera)[None, :2] + d[:, None] * ray[None, :2])
        owners.append(np.full(d.size, k))
    owner = np.concatenate(owners)
    boxes = obj.place(owner, np.concatenate(xys), np.tile(y, len(obj.evs)))
    iou = obj.iou(owner, boxes).reshape(len(obj.evs), depths.size, yaws.size)
    best = np.argmax(iou, axis=1)  # (N, Y)
    boxes = boxes.reshape(len(obj.evs), depths.size, yaws.size, 7)
    n, ny = np.meshgrid(np.arange(len(obj.evs)), np.arange(yaws.size), indexing="ij")
    return n.reshape(-1), boxes[n, best, ny].reshape(-1, 7)


def lshape_seeds(obj: Objective, params: SearchParams) -> tuple[np.ndarray, np.ndarray]:
    """Point seeds: for each of an object's largest depth clusters and ``seed_yaws`` yaws (plus the
    cluster's L-shape-fit yaw and its perpendicular), the prior-size box whose sensor-facing faces touch the
    cluster's extremes, extending away from the sensor. Returns (owner (S,), boxes (S, 7))."""
    owners, xys, yaws_all = [], [], []
    for k, ev in enumerate(obj.evs):
        for idx in ev.clusters[: params.max_clusters]:
            pts = ev.support[idx, :2]
            yaws = list(_yaw_grid(params.seed_yaws))
            if pts.shape[0] >= 3:  # the rectangle's sides, either of which may be the length
                angle = lshape_yaw(pts)
                yaws.extend([angle, angle + np.pi / 2.0])
            yaws = np.asarray(yaws)
            c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
            lx = pts[None, :, 0] * c + pts[None, :, 1] * s  # (Y, n), sensor at the local origin
            ly = -pts[None, :, 0] * s + pts[None, :, 1] * c
            cx = _away_from_sensor(lx.min(axis=1), lx.max(axis=1), ev.prior[0] / 2.0)
            cy = _away_from_sensor(ly.min(axis=1), ly.max(axis=1), ev.prior[1] / 2.0)
            xys.append(np.stack([cx * c[:, 0] - cy * s[:, 0], cx * s[:, 0] + cy * c[:, 0]], axis=1))
            yaws_all.append(yaws)
            owners.append(np.full(yaws.size, k))
    if not owners:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 7))
    owner = np.concatenate(owners)
    return owner, obj.place(owner, np.concatenate(xys), np.concatenate(yaws_all))


def lshape_yaw(xy: np.ndarray, steps: int = 90, d_min: float = 0.02) -> float:
    """Orientation (radians, modulo pi/2) of the rectangle that best fits BEV points (n, 2) in the
    sense of the closeness criterion of L-shape fitting (Zhang et al., IV 2017): the points lie
    close to the rectangle's edges. The minimum-area rectangle is ambiguous for L-shaped returns
    (it may align with the L's hypotenuse); closeness is not."""
    angles = np.arange(steps) * (np.pi / 2.0 / steps)
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    x = xy[None, :, 0] * c + xy[None, :, 1] * s
    y = -xy[None, :, 0] * s + xy[None, :, 1] * c
    dx = np.minimum(x - x.min(axis=1, keepdims=True), x.max(axis=1, keepdims=True) - x)
    dy = np.minimum(y - y.min(axis=1, keepdims=True), y.max(axis=1, keepdims=True) - y)
    closeness = (1.0 / np.maximum(np.minimum(dx, dy), d_min)).sum(axis=1)
    return float(angles[int(np.argmax(closeness))])


def _away_from_sensor(lo: np.ndarray, hi: np.ndarray, half: float) -> np.ndarray:
    """Box-centre coordinate along one axis (sensor at 0): the face nearer the sensor on the
    points' near extreme, the box extending away; the points' middle when they span the box or
    straddle the sensor."""
    mid = (lo + hi) / 2.0
    near_face = np.where(mid >= 0, lo + half, hi - half)
    spans = (hi - lo) >= 2.0 * half
    straddles = (lo < 0) & (hi > 0)
    return np.where(spans | straddles, mid, near_face)


def select_seeds(obj: Objective, owner: np.ndarray, seeds: np.ndarray,
                 params: SearchParams) -> tuple[np.ndarray, np.ndarray]:
    """Per object, the ``top_seeds`` best seeds whose BEV centres are at least half the prior's
    diagonal apart and whose ``J`` is within ``seed_margin`` of the object's best seed.
    Returns (owner (K,), boxes (K, 7))."""
    values = obj(owner, seeds)
    keep: list[int] = []
    for k in range(len(obj.evs)):
        mine = np.flatnonzero(owner == k)
        min_dist = 0.5 * float(np.hypot(obj.priors[k, 0], obj.priors[k, 1]))
        chosen: list[int] = []
        for i in mine[np.argsort(-values[mine], kind="stable")]:
            if chosen and values[i] < values[chosen[0]] - params.seed_margin:
                break
            if all(np.hypot(*(seeds[i, :2] - seeds[j, :2])) >= min_dist for j in chosen):
                chosen.append(int(i))
            if len(chosen) == params.top_seeds:
                break
        keep.extend(chosen)
    keep_a = np.asarray(keep, dtype=np.int64)
    return owner[keep_a], seeds[keep_a]


def refine(obj: Objective, owner: np.ndarray, seeds: np.ndarray,
           params: SearchParams) -> tuple[np.ndarray, np.ndarray]:
    """Pattern search from ``seeds`` (K, 7) over (radial, lateral, yaw, l, w, h scales).

    Each round evaluates +-step on every coordinate of every seed and the combination of every
    coordinate's improving move (one batched evaluation per round for all objects); a seed moves
    to the best of these when it improves ``J``. Coordinates whose moves did not improve halve
    their step. Radial steps grow with range (so does depth uncertainty). Returns the refined
    boxes (K, 7) and ``J`` (K,).
    """
    k = seeds.shape[0]
    x = np.concatenate([np.zeros((k, 2)), seeds[:, 6:7], seeds[:, 3:6] / obj.priors[owner]], axis=1)
    base = seeds[:, :2].copy()
    rng = np.hypot(base[:, 0], base[:, 1])
    radial = base / np.maximum(rng, 1e-6)[:, None]
    lateral = np.stack([-radial[:, 1], radial[:, 0]], axis=1)
    st = params.step_scale
    steps = np.tile([params.step_radial, params.step_lateral, params.step_yaw, st, st, st], (k, 1))
    steps[:, 0] *= np.maximum(1.0, rng / 20.0)
    lo, hi = params.scale_range

    def boxes_of(v: np.ndarray, rows: np.ndarray) -> np.ndarray:
        xy = base[rows] + v[:, 0:1] * radial[rows] + v[:, 1:2] * lateral[rows]
        return obj.place(owner[rows], xy, v[:, 2], np.clip(v[:, 3:6], lo, hi))

    rows = np.arange(k)
    val = obj(owner, boxes_of(x, rows))
    eye = np.eye(6)
    for _ in range(params.refine_rounds):
        plus = x[:, None, :] + eye[None] * steps[:, None, :]  # (K, 6, 6)
        minus = x[:, None, :] - eye[None] * steps[:, None, :]
        single = np.concatenate([plus, minus], axis=1)  # (K, 12, 6)
        sv = obj(np.repeat(owner, 12), boxes_of(single.reshape(-1, 6), np.repeat(rows, 12))).reshape(k, 12)
        both = sv.reshape(k, 2, 6)
        improves = both.max(axis=1) > val[:, None] + 1e-9
        move = np.where(improves, np.where(both.argmax(axis=1) == 0, 1.0, -1.0) * steps, 0.0)
        combo = x + move
        cv_ = obj(owner, boxes_of(combo, rows))
        pick = np.argmax(sv, axis=1)
        single_val = sv[rows, pick]
        use_combo = cv_ >= single_val
        cand = np.where(use_combo[:, None], combo, single[rows, pick])
        cand_val = np.where(use_combo, cv_, single_val)
        better = cand_val > val + 1e-9
        x[better] = cand[better]
        x[:, 3:6] = np.clip(x[:, 3:6], lo, hi)
        val[better] = cand_val[better]
        steps = np.where(improves, steps, steps * 0.5)
    return boxes_of(x, rows), val


def _finish(obj: Objective, owner: np.ndarray, boxes: np.ndarray, values: np.ndarray,
            params: SearchParams) -> list[DefaultResult]:
    """Best refined box per object, with its evidence summary."""
    best = np.array([np.flatnonzero(owner == k)[np.argmax(values[owner == k])] for k in range(len(obj.evs))])
    win, win_owner = boxes[best], owner[best]
    iou, gain, surface = obj.terms(win_owner, win)
    out = []
    for k in range(len(obj.evs)):
        ev = obj.evs[k]
        n_in = int(inside(ev.support, win[k : k + 1], params.inside_margin).sum())
        g = max(float(gain[k]), 0.0)
        score_geo = float(np.clip(0.5 * iou[k] + 0.5 * g / (g + params.support_prior), 0.0, 1.0))
        out.append(DefaultResult(win[k].copy(), float(values[best[k]]), float(iou[k]), n_in, int(surface[k]),
                                 score_geo))
    return out


def fit_objects(evidences: list[Evidence], ground: GroundModel, params: SearchParams,
                extra_seeds: list[np.ndarray] | None = None) -> list[DefaultResult]:
    """The best box of every object, all searched together (batched across objects).

    Seeds: the IoU sweep, the clusters' L-shape placements and ``extra_seeds[k]`` (n_k, 7) of
    object k when given.
    """
    if not evidences:
        return []
    obj = Objective(evidences, ground, params)
    owners, seeds = zip(sweep_seeds(obj, params), lshape_seeds(obj, params))
    owners, seeds = list(owners), list(seeds)
    for k, extra in enumerate(extra_seeds or []):
        if extra is not None and len(extra):
            owners.append(np.full(len(extra), k))
            seeds.append(np.asarray(extra, dtype=np.float64).reshape(-1, 7))
    owner, boxes = select_seeds(obj, np.concatenate(owners), np.concatenate(seeds), params)
    boxes, values = refine(obj, owner, boxes, params)
    return _finish(obj, owner, boxes, values, params)


def fit_object(ev: Evidence, ground: GroundModel, params: SearchParams) -> DefaultResult:
    """The best box of one object (see :func:`fit_objects`)."""
    return fit_objects([ev], ground, params)[0]


def fit_joint(groups: list[list[Evidence]], seeds: list[np.ndarray], ground: GroundModel,
              params: SearchParams) -> list[DefaultResult]:
    """One box per object seen by several detections (cameras), all objects searched together.

    ``groups[k]``: the evidences of object k (their 2D boxes are averaged in the IoU term, their
    returns united); ``seeds[k]`` (n_k, 7) its starting boxes, e.g. the per-camera boxes.
    """
    if not groups:
        return []
    merged = []
    for evs in groups:
        ev = evs[0]
        for other in evs[1:]:
            ev = ev.merged(other)
        merged.append(ev)
    obj = Objective(merged, ground, params)
    owner = np.concatenate([np.full(len(sd), k) for k, sd in enumerate(seeds)])
    starts = np.concatenate([np.asarray(sd, dtype=np.float64).reshape(-1, 7) for sd in seeds])
    owner, boxes = select_seeds(obj, owner, starts, params)
    boxes, values = refine(obj, owner, boxes, params)
    return _finish(obj, owner, boxes, values, params)


def heading_from_ego(yaw: np.ndarray, ego_forward_yaw: float) -> np.ndarray:
    """Resolve the pi ambiguity: the heading (yaw or yaw + pi) closer to the ego's forward
    direction, normalised to [-pi, pi)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    flip = np.cos(yaw - ego_forward_yaw) < 0
    return normalize_yaw(np.where(flip, yaw + np.pi, yaw))
