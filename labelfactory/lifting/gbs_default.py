"""Our Greedy Box Seeker: ground-aware, visibility-checked, coarse-to-fine box search.

It fixes the weaknesses of FnP's GBS listed in ``docs/gbs.md``:

* **ground** (:mod:`labelfactory.lifting.ground`): returns less than ``ground_tolerance`` above
  the estimated ground never support a box (they can only refute one), and every candidate rests
  on the ground (``z = ground(x, y) + h / 2``);
* **visibility** (:func:`labelfactory.lifting.scoring.visibility_gain`): a return supports a box
  when it lies on the box's sensor-facing surface (``surface_offset`` inside it: annotated boxes
  enclose mirrors, limbs, rounded bodies), and refutes it when it lies deep inside, is seen
  *through* the box, or sits in front of it on a ray that continues into it (a 2D detection sees
  its object as the front-most surface in its box);
* **shared returns**: a return inside k 2D boxes of its camera counts 1/k, so neighbours with
  overlapping boxes (rows of barriers, groups of pedestrians) do not claim each other's returns
  (:mod:`labelfactory.lifting.evidence`);
* **search** (all objects of a frame in one batch: every stage is one vectorised call, never a
  loop over detections or cameras):

  1. *seeds*: (a) a coarse-to-fine depth sweep along the ray through the 2D box centre, scored by
     the projected IoU alone (a far object between scan lines still gets a box):
     ``depth_sweep_steps`` geometric depths x ``sweep_yaws`` yaws, then ``sweep_refine_levels``
     bisections of the best depth per yaw; (b) the largest depth clusters of the support, placed
     by an L-shape rule (sensor-facing faces on the cluster's extremes) for ``seed_yaws`` yaws and
     the cluster's L-shape-fit yaw and its perpendicular (closeness criterion);
  2. *selection*: the ``top_seeds`` best distinct seeds of every object;
  3. *refinement*: a pattern search over (radial, lateral, yaw, l, w, h scales) with halving
     steps; after ``prune_after`` rounds only each object's best seed goes on. The 12
     exploratory moves of a seed are ranked by a cheap estimate of ``J``
     (:meth:`~labelfactory.lifting.objective.Objective.cheap`: ``lite_points`` /
     ``lite_ground_points`` returns, unclipped image rectangles); only the proposed move (the
     best single move and the combination of the improving ones) is scored exactly, and ``J``
     never decreases;

* **objective** (:mod:`labelfactory.lifting.objective`) ``J = w_iou IoU + w_fit sum(w_p gain_p)
  / (sum w_p + support_prior) - w_size sum(log(scale)^2)`` with the IoU of the box's image
  rectangle (silhouette clipped to the image) and the 2D box;
* **cross-camera merging** (:mod:`labelfactory.lifting.merge`): same-class boxes of different
  cameras that overlap (at most one per camera) become one object: of the per-camera boxes the
  one that best explains all its 2D boxes and the union of the returns wins (refined further for
  ``joint_rounds`` rounds);
* **heading**: LiDAR geometry fixes yaw only modulo pi (a box and its half-turn are the same
  box); the heading over the full turn is the one closer to the ego's forward direction (most
  traffic moves along the ego's road axis: right for same-direction traffic, off by pi for
  oncoming traffic and a coin flip for objects across the road axis - which 3D IoU and centre
  distance do not see, nuScenes' AOE does; no cheap geometric cue tells a box's front from its
  back, see ``tools/measure_real_lifting.py``);
* **empty detections**: a detection without support keeps its geometric box, its score scaled
  by ``empty_score_scale`` (``keep_empty=False`` drops it instead);
* **score** ``= score_2d * (1 - geo_weight + geo_weight * score_geo)``, ``score_geo = (IoU +
  g / (g + support_prior)) / 2`` with ``g`` the positive visibility gain of the winner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labelfactory.geometry.boxes import normalize_yaw
from labelfactory.geometry.projection import MIN_DEPTH
from labelfactory.lifting.evidence import Evidence
from labelfactory.lifting.frustum import camera_centre, pixel_rays
from labelfactory.lifting.ground import GroundModel
from labelfactory.lifting.objective import Objective
from labelfactory.lifting.search_params import SearchParams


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


# --------------------------------------------------------------------------- seeds


def _yaw_grid(num: int) -> np.ndarray:
    return np.arange(num) * (np.pi / num)


def sweep_seeds(obj: Objective, params: SearchParams) -> tuple[np.ndarray, np.ndarray]:
    """Geometric seeds of every object: prior-size boxes on the ray through the centre of its
    first 2D box, ``sweep_yaws`` yaws; per yaw the depth of best projected IoU, found on a
    geometric grid of ``depth_sweep_steps`` depths and bisected ``sweep_refine_levels`` times in
    log depth. The grid starts where the box is wholly in front of the camera (half its diagonal
    beyond the near plane): nearer boxes are slow to project exactly and their objects have
    LiDAR support (point seeds). Returns (owner (N * Y,), boxes (N * Y, 7))."""
    n = len(obj.evs)
    yaws = _yaw_grid(params.sweep_yaws)
    ny = yaws.size
    origin, ray = np.zeros((n, 2)), np.zeros((n, 2))
    cameras: dict[str, list[int]] = {}
    for k, ev in enumerate(obj.evs):
        cameras.setdefault(ev.views[0].camera.name, []).append(k)
    for idx in cameras.values():
        cam = obj.evs[idx[0]].views[0].camera
        rect = np.stack([obj.evs[k].views[0].rect for k in idx])
        centre = np.column_stack([(rect[:, 0] + rect[:, 2]) / 2.0, (rect[:, 1] + rect[:, 3]) / 2.0])
        ray[idx] = pixel_rays(centre, cam)[:, :2]
        origin[idx] = camera_centre(cam)[:2]
    start = np.maximum(params.min_depth, MIN_DEPTH + 0.5 * np.linalg.norm(obj.priors, axis=1))
    log_lo = np.log(start)
    log_hi = np.log(np.maximum(params.max_depth, start * 1.01))
    steps = params.depth_sweep_steps
    owner = np.repeat(np.arange(n), ny)
    yaw = np.tile(yaws, n)

    grid = log_lo[:, None] + (log_hi - log_lo)[:, None] * np.linspace(0.0, 1.0, steps)[None]  # (N, S)
    g_owner = np.repeat(np.arange(n), steps * ny)
    g_log = np.repeat(grid.reshape(-1), ny)
    g_yaw = np.tile(yaws, n * steps)
    g_boxes = obj.place(g_owner, origin[g_owner] + np.exp(g_log)[:, None] * ray[g_owner], g_yaw)
    g_iou = obj.iou(g_owner, g_boxes, exact=False).reshape(n, steps, ny)
    best = np.argmax(g_iou, axis=1)  # (N, Y)
    rows = np.arange(n)[:, None]
    cur_log = grid[rows, best].reshape(-1)
    cur_iou = g_iou[rows, best, np.arange(ny)[None]].reshape(-1)
    cur_boxes = g_boxes.reshape(n, steps, ny, 7)[rows, best, np.arange(ny)[None]].reshape(-1, 7)
    step = np.repeat((log_hi - log_lo) / (steps - 1), ny)
    lo_b, hi_b = np.repeat(log_lo, ny), np.repeat(log_hi, ny)
    for _ in range(params.sweep_refine_levels):
        step = step / 2.0
        trial = np.clip(np.concatenate([cur_log - step, cur_log + step]), np.tile(lo_b, 2), np.tile(hi_b, 2))
        xy = np.tile(origin[owner], (2, 1)) + np.exp(trial)[:, None] * np.tile(ray[owner], (2, 1))
        boxes = obj.place(np.tile(owner, 2), xy, np.tile(yaw, 2))
        iou = obj.iou(np.tile(owner, 2), boxes, exact=False).reshape(2, -1)
        side = np.argmax(iou, axis=0)  # ties: the nearer depth
        idx = side * owner.size + np.arange(owner.size)
        best_iou = iou[side, np.arange(owner.size)]
        better = best_iou > cur_iou
        cur_log[better], cur_iou[better], cur_boxes[better] = trial[idx[better]], best_iou[better], boxes[idx[better]]
    if params.sweep_spread <= 0.0:
        return owner, cur_boxes
    # The sweep's IoU optimum is where a prior-size box fits the 2D box, not necessarily where the
    # object is: seeds a little nearer and farther give the refinement other basins.
    spread = np.log1p(params.sweep_spread)
    trial = np.concatenate([cur_log - spread, cur_log + spread])
    xy = np.tile(origin[owner], (2, 1)) + np.exp(trial)[:, None] * np.tile(ray[owner], (2, 1))
    spread_boxes = obj.place(np.tile(owner, 2), xy, np.tile(yaw, 2))
    return np.concatenate([owner, owner, owner]), np.concatenate([cur_boxes, spread_boxes])


def lshape_yaws(xy: np.ndarray, sizes: np.ndarray, coarse: int = 30, fine: int = 1,
                d_min: float = 0.02) -> np.ndarray:
    """Orientation (radians, in [0, pi/2)) of the rectangle that best fits each group of BEV
    points in the sense of the closeness criterion of L-shape fitting (Zhang et al., IV 2017):
    the points lie close to the rectangle's edges. The minimum-area rectangle is ambiguous for
    L-shaped returns (it may align with the L's hypotenuse); closeness is not.

    ``xy`` (n, 2): the groups' points, contiguous; ``sizes`` (C,) points per group (>= 1).
    Coarse-to-fine: ``coarse`` angles over [0, pi/2), then the best one +- ``fine`` steps of a
    third of the coarse spacing. Returns (C,).
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    starts = np.cumsum(sizes) - sizes
    seg = np.repeat(np.arange(sizes.size), sizes)
    px, py = xy[:, 0], xy[:, 1]

    def closeness(angles: np.ndarray) -> np.ndarray:  # (A, n) per-point angles -> (C, A)
        c, s = np.cos(angles), np.sin(angles)
        x = px * c + py * s
        y = py * c - px * s
        dx = np.minimum(x - _seg_min(x, starts)[:, seg], _seg_max(x, starts)[:, seg] - x)
        dy = np.minimum(y - _seg_min(y, starts)[:, seg], _seg_max(y, starts)[:, seg] - y)
        return np.add.reduceat(1.0 / np.maximum(np.minimum(dx, dy), d_min), starts, axis=1).T

    spacing = np.pi / 2.0 / coarse
    grid = np.arange(coarse) * spacing
    best = grid[np.argmax(closeness(grid[:, None]), axis=1)]  # (C,)
    if fine == 0:
        return best
    offsets = np.arange(-fine, fine + 1) * (spacing / 3.0)
    cand = np.mod(best[:, None] + offsets[None], np.pi / 2.0)  # (C, F)
    pick = np.argmax(closeness(cand[seg].T), axis=1)
    return cand[np.arange(sizes.size), pick]


def _seg_min(values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Minimum of every contiguous segment (starting at ``starts``) along the last axis."""
    return np.minimum.reduceat(values, starts, axis=-1)


def _seg_max(values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Maximum of every contiguous segment (starting at ``starts``) along the last axis."""
    return np.maximum.reduceat(values, starts, axis=-1)


def lshape_yaw(xy: np.ndarray, d_min: float = 0.02) -> float:
    """:func:`lshape_yaws` of one group of BEV points (n >= 1, 2)."""
    return float(lshape_yaws(np.asarray(xy, dtype=np.float64), np.array([xy.shape[0]]), d_min=d_min)[0])


def lshape_seeds(obj: Objective, params: SearchParams) -> tuple[np.ndarray, np.ndarray]:
    """Point seeds: for each of an object's ``max_clusters`` largest depth clusters and
    ``seed_yaws`` yaws (plus, for clusters of 3 or more returns, the cluster's L-shape-fit yaw and
    its perpendicular), the prior-size box whose sensor-facing faces touch the cluster's
    extremes, extending away from the sensor. Returns (owner (S,), boxes (S, 7))."""
    parts, owners = [], []
    for k, ev in enumerate(obj.evs):
        for idx in ev.clusters[: params.max_clusters]:
            parts.append(ev.support[idx, :2])
            owners.append(k)
    if not parts:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 7))
    sizes = np.array([p.shape[0] for p in parts])
    xy = np.concatenate(parts)
    owner_c = np.asarray(owners, dtype=np.int64)
    angle = lshape_yaws(xy, sizes)
    yaws = np.concatenate([np.broadcast_to(_yaw_grid(params.seed_yaws), (sizes.size, params.seed_yaws)),
                           np.stack([angle, angle + np.pi / 2.0], axis=1)], axis=1)  # (C, Y + 2)
    valid = np.ones(yaws.shape, dtype=bool)
    valid[:, params.seed_yaws:] = sizes[:, None] >= 3  # the rectangle's sides: either may be the length
    starts = np.cumsum(sizes) - sizes
    seg = np.repeat(np.arange(sizes.size), sizes)
    c, s = np.cos(yaws), np.sin(yaws)
    lx = xy[:, 0:1] * c[seg] + xy[:, 1:2] * s[seg]  # (n, Y + 2), sensor at the local origin
    ly = xy[:, 1:2] * c[seg] - xy[:, 0:1] * s[seg]
    half = obj.priors[owner_c] / 2.0
    cx = _away_from_sensor(_seg_min(lx.T, starts).T, _seg_max(lx.T, starts).T, half[:, 0:1])
    cy = _away_from_sensor(_seg_min(ly.T, starts).T, _seg_max(ly.T, starts).T, half[:, 1:2])
    centre = np.stack([cx * c - cy * s, cx * s + cy * c], axis=-1)  # (C, Y + 2, 2)
    owner = np.broadcast_to(owner_c[:, None], yaws.shape)[valid]
    return owner, obj.place(owner, centre[valid], yaws[valid])


def _away_from_sensor(lo: np.ndarray, hi: np.ndarray, half: np.ndarray) -> np.ndarray:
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
    diagonal apart and whose ``J`` is within ``seed_margin`` of the object's best seed (greedy in
    descending ``J``, ties: input order; ``J`` estimated by :meth:`Objective.cheap` when
    ``cheap_selection``). Returns (owner (K,), boxes (K, 7)), grouped by owner."""
    values = obj.cheap(owner, seeds) if params.cheap_selection else obj(owner, seeds)
    order = np.lexsort((-values, owner))
    own, val, xy = owner[order], values[order], seeds[order, :2]
    first = np.r_[True, own[1:] != own[:-1]]
    best = np.maximum.reduceat(val, np.flatnonzero(first))[np.cumsum(first) - 1]
    available = val >= best - params.seed_margin
    min_dist = 0.5 * np.hypot(obj.priors[own, 0], obj.priors[own, 1])
    chosen = np.zeros(own.size, dtype=bool)
    for _ in range(params.top_seeds):
        idx = np.flatnonzero(available)
        if idx.size == 0:
            break
        pick = idx[np.r_[True, own[idx[1:]] != own[idx[:-1]]]]  # first available of each owner
        chosen[pick] = True
        available[pick] = False
        anchor = np.full((len(obj.evs), 2), np.nan)
        anchor[own[pick]] = xy[pick]
        near = np.hypot(*(xy - anchor[own]).T) < min_dist  # NaN (no pick for the owner): False
        available &= ~near
    keep = order[chosen]
    return owner[keep], seeds[keep]


# --------------------------------------------------------------------------- refinement


def pattern_search(obj: Objective, owner: np.ndarray, seeds: np.ndarray, params: SearchParams,
                   rounds: int | None = None,
                   prune_after: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pattern search from ``seeds`` (K, 7) over (radial, lateral, yaw, l, w, h scales).

    Each round explores +-step along every coordinate of every seed, ranked by
    :meth:`Objective.cheap` (with the seed itself, so the estimates compare like with like); the
    combination of every improving move and the best single move are then scored exactly, and a
    seed moves to the better one when it improves ``J``. Coordinates whose moves did not improve
    halve their step. Radial steps grow with range (so does depth
    uncertainty). After ``prune_after`` rounds (default ``params.prune_after``) only the best
    seed of every object goes on. A round is two batched calls for all objects. Returns the
    refined (owner (K',), boxes (K', 7), ``J`` (K',)).
    """
    rounds = params.refine_rounds if rounds is None else rounds
    prune_after = params.prune_after if prune_after is None else prune_after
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

    val = obj(owner, boxes_of(x, np.arange(k)))
    eye = np.eye(6)
    for r in range(rounds):
        if r == prune_after:
            keep = _best_per_owner(owner, val)
            x, base, radial, lateral, steps, owner, val = (
                a[keep] for a in (x, base, radial, lateral, steps, owner, val))
            k = keep.size
        rows = np.arange(k)
        # Exploration: the seed, then +step and -step on each coordinate, (K, 13, 6).
        delta = eye[None] * steps[:, None, :]
        trial = np.concatenate([x[:, None], x[:, None] + delta, x[:, None] - delta], axis=1)
        est = obj.cheap(np.repeat(owner, 13), boxes_of(trial.reshape(-1, 6), np.repeat(rows, 13))).reshape(k, 13)
        both = est[:, 1:].reshape(k, 2, 6)
        improves = both.max(axis=1) > est[:, :1] + 1e-9
        move = np.where(improves, np.where(both.argmax(axis=1) == 0, 1.0, -1.0) * steps, 0.0)
        # The combination of every improving move and the best single move, scored exactly (one
        # candidate when a single coordinate improves: then both are the same box).
        live = np.flatnonzero(improves.any(axis=1))
        best_single = trial[live, 1 + np.argmax(est[live, 1:], axis=1)]
        two = improves[live].sum(axis=1) > 1
        cand = np.concatenate([x[live] + move[live], best_single[two]])
        cand_rows = np.concatenate([live, live[two]])
        cv = obj(owner[cand_rows], boxes_of(cand, cand_rows))
        choice = np.arange(live.size)
        pos, alt = np.flatnonzero(two), live.size + np.arange(int(two.sum()))
        use_alt = cv[alt] > cv[pos]
        choice[pos[use_alt]] = alt[use_alt]
        better = cv[choice] > val[live] + 1e-9
        x[live[better]] = cand[choice[better]]
        x[:, 3:6] = np.clip(x[:, 3:6], lo, hi)
        val[live[better]] = cv[choice[better]]
        steps = np.where(improves, steps, steps * 0.5)
    return owner, boxes_of(x, np.arange(k)), val


def _best_per_owner(owner: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Row index of the highest value of every owner (ties: first row), ascending by owner."""
    order = np.lexsort((-values, owner))
    return order[np.r_[True, owner[order][1:] != owner[order][:-1]]]


def _finish(obj: Objective, owner: np.ndarray, boxes: np.ndarray, values: np.ndarray,
            params: SearchParams) -> list[DefaultResult]:
    """Best refined box per object, with its evidence summary."""
    best = _best_per_owner(owner, values)  # one per object: every object has a seed
    win = boxes[best]
    everyone = np.arange(len(obj.evs))
    iou = obj.iou(everyone, win)
    gain, surface = obj.gain(everyone, win, surface=True)
    n_in = count_inside(obj, win, params.inside_margin)
    g = np.maximum(gain, 0.0)
    score_geo = np.clip(0.5 * iou + 0.5 * g / (g + params.support_prior), 0.0, 1.0)
    return [DefaultResult(win[k].copy(), float(values[best[k]]), float(iou[k]), int(n_in[k]), int(surface[k]),
                          float(score_geo[k])) for k in everyone]


def count_inside(obj: Objective, boxes: np.ndarray, margin: float) -> np.ndarray:
    """Support returns of object k within ``margin`` of the inside of ``boxes[k]`` (N, 7), (N,)."""
    sup = obj.points  # sets 0 .. N-1: the support returns, points-major (P, N)
    n = boxes.shape[0]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    dx, dy = sup.x[:, :n] - boxes[:, 0], sup.y[:, :n] - boxes[:, 1]
    inside = ((np.abs(dx * c + dy * s) <= boxes[:, 3] / 2.0 + margin)
              & (np.abs(dy * c - dx * s) <= boxes[:, 4] / 2.0 + margin)
              & (np.abs(sup.z[:, :n] - boxes[:, 2]) <= boxes[:, 5] / 2.0 + margin))
    real = np.arange(sup.x.shape[0])[:, None] < sup.count[None, :n]
    return (inside & real).sum(axis=0)


# --------------------------------------------------------------------------- entry points


def fit_objects(evidences: list[Evidence], ground: GroundModel, params: SearchParams) -> list[DefaultResult]:
    """The best box of every object, all searched together (pass every detection of a frame:
    each search stage is one batched call). Seeds: the IoU sweep and the clusters' L-shape
    placements."""
    if not evidences:
        return []
    obj = Objective(evidences, ground, params)
    (o1, s1), (o2, s2) = sweep_seeds(obj, params), lshape_seeds(obj, params)
    owner, boxes = select_seeds(obj, np.concatenate([o1, o2]), np.concatenate([s1, s2]), params)
    owner, boxes, values = pattern_search(obj, owner, boxes, params)
    return _finish(obj, owner, boxes, values, params)


def fit_object(ev: Evidence, ground: GroundModel, params: SearchParams) -> DefaultResult:
    """The best box of one object (see :func:`fit_objects`)."""
    return fit_objects([ev], ground, params)[0]


def fit_joint(groups: list[list[Evidence]], seeds: list[np.ndarray], ground: GroundModel,
              params: SearchParams) -> list[DefaultResult]:
    """One box per object seen by several detections (cameras), all objects searched together.

    ``groups[k]``: the evidences of object k (their 2D boxes are averaged in the IoU term, their
    returns united); ``seeds[k]`` (n_k, 7) its starting boxes, e.g. the per-camera boxes: the
    best of them under the joint objective is refined for ``joint_rounds`` rounds.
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
    owner, boxes, values = pattern_search(obj, owner, starts, params, rounds=params.joint_rounds, prune_after=0)
    return _finish(obj, owner, boxes, values, params)


def heading_from_ego(yaw: np.ndarray, ego_forward_yaw: float) -> np.ndarray:
    """Resolve the pi ambiguity: the heading (yaw or yaw + pi) closer to the ego's forward
    direction, normalised to [-pi, pi)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    flip = np.cos(yaw - ego_forward_yaw) < 0
    return normalize_yaw(np.where(flip, yaw + np.pi, yaw))
