"""Find n' Propagate's Greedy Box Seeker (FnP, ECCV'24), re-implemented faithfully and vectorised.

Per 2D detection (``FrustumProposerOG.get_proposals`` with the published ``PARAMS``):

1. ``B`` = all in-image LiDAR points whose pixel falls in the 2D box (no ground removal, no depth
   gating). No point -> the detection is dropped.
2. Depth interval ``[q_lo, q_hi]`` of their camera depths (quantiles 0.0 and 0.25), clamped to
   ``[2, 50]`` m; the 8 frustum corners of the 2D box over that interval, back in the lidar frame,
   clamped coordinate-wise to the intersection of their AABB with the AABB of ``B``.
3. 6 centres from the near-face centroid to the far-face centroid of the clamped frustum; at each,
   10 yaws ``linspace(0, pi, 10)`` and one size ``0.957 x`` the class prior -> 60 boxes.
4. Push-back: with ``f`` the soft-min (softmax of minus the range, 1 m temperature) of the 8
   corners, the centre moves by ``centre - f`` so the sampled point becomes the visible front.
   Boxes whose ``f`` is 50 m or more away are dropped.
5. Keep boxes whose projected, image-clamped 2D box has IoU > 0.3 with the detection.
6. ``n`` = points of ``B`` inside each box (OpenPCDet ``points_in_boxes_gpu`` rule);
   score = ``n / (max n + 1e-8) + IoU``; the best box wins (the no-op NMS and top-1).

:func:`search_vectorised` generates, pushes back, range-gates and projects the candidates of all
detections of a camera in one batch and scores all candidates of a detection in one
``(M, |B|)`` points-in-boxes call; :func:`search_loop` is the per-candidate loop of the original
code (one points-in-box call per candidate), kept as the reference the tests and
``bench/gbs.py`` compare against. Both return bit-identical results: every per-candidate
operation is element-wise (no BLAS reductions whose order depends on the batch).

Tie-breaking: the best score's first candidate (centre-major, then yaw) wins; FnP sorts with a
non-stable GPU sort, so its choice among exact ties is unspecified.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labelfactory.geometry.iou import iou_2d, iou_2d_paired
from labelfactory.lifting.frustum import CameraView, box_corners_elementwise, frustum_corners, project_corners_rect

#: OpenPCDet ``points_in_boxes_gpu`` BEV margin (metres).
ROIAWARE_MARGIN = 1e-5


class FnPParams(BaseModel):
    """The GBS search knobs; defaults are the published FnP configuration (module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: quantiles of the in-box camera depths bounding the search interval (FnP ``lq``, ``uq``).
    depth_quantiles: tuple[float, float] = (0.0, 0.25)
    #: clamp of that interval, metres (FnP ``frustum_min``, ``max_dist``).
    frustum_depth: tuple[float, float] = (2.0, 50.0)
    #: candidates whose pushed-back front is this far or farther from the sensor are dropped, m.
    max_range: float = Field(50.0, gt=0)
    #: centres sampled along the frustum axis (``num_mags``).
    num_depths: int = Field(6, ge=1)
    #: yaws in ``linspace(yaw_range[0], yaw_range[1], num_yaws)`` (``num_rotations``).
    num_yaws: int = Field(10, ge=1)
    #: [first, last] yaw of those candidates, radians.
    yaw_range: tuple[float, float] = (0.0, float(np.pi))
    #: size multipliers of the class prior (``linspace(size_min, size_max, num_sizes)``).
    size_scales: tuple[float, ...] = (0.957,)
    #: clamp the frustum corners to the AABB of the in-box points (``clamp_bottom``).
    clamp_frustum: bool = True
    #: soft-min temperature of the push-back, metres.
    front_temperature: float = Field(1.0, gt=0)
    #: candidates need projected IoU above this (``min_cam_iou``).
    min_projected_iou: float = Field(0.3, ge=0, le=1)
    #: weights of the normalised point count and of the IoU (``dns_w``, ``iou_w``).
    density_weight: float = 1.0
    #: weight of the projected IoU in a candidate's score.
    iou_weight: float = 1.0


@dataclass(frozen=True)
class FnPResult:
    """Best box of one detection. ``box`` (7,); ``score`` = density + IoU term of the winner
    (in ``[0, density_weight + iou_weight]``); ``iou`` its projected IoU; ``count`` the in-rect
    points inside it; ``num_candidates`` how many candidates survived the range and IoU gates."""

    box: np.ndarray
    score: float
    iou: float
    count: int
    num_candidates: int


def points_in_boxes_roiaware(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """OpenPCDet ``points_in_boxes_gpu`` membership: ``|z - cz| <= h/2`` and
    ``|local x| < l/2 + 1e-5``, ``|local y| < w/2 + 1e-5``. (P, 3), (M, 7) -> bool (M, P)."""
    dx = points[None, :, 0] - boxes[:, None, 0]
    dy = points[None, :, 1] - boxes[:, None, 1]
    dz = points[None, :, 2] - boxes[:, None, 2]
    c = np.cos(boxes[:, 6])[:, None]
    s = np.sin(boxes[:, 6])[:, None]
    lx = dx * c + dy * s
    ly = -dx * s + dy * c
    return (
        (np.abs(dz) <= boxes[:, None, 5] / 2.0)
        & (np.abs(lx) < boxes[:, None, 3] / 2.0 + ROIAWARE_MARGIN)
        & (np.abs(ly) < boxes[:, None, 4] / 2.0 + ROIAWARE_MARGIN)
    )


def soft_front(corners: np.ndarray, temperature: float) -> np.ndarray:
    """Soft-min corner by range from the lidar origin. ``corners`` (..., 8, 3) -> (..., 3)."""
    rng = np.sqrt(corners[..., 0] ** 2 + corners[..., 1] ** 2 + corners[..., 2] ** 2)
    logits = -rng / temperature
    w = np.exp(logits - logits.max(axis=-1, keepdims=True))
    w = w / w.sum(axis=-1, keepdims=True)
    return (w[..., None] * corners).sum(axis=-2)


@dataclass(frozen=True)
class SearchSetup:
    """Everything fixed per detection before the candidate search.

    ``points`` (n, 3): in-rect points (lidar); ``centres`` (D, 3) sampled along the clamped
    frustum axis; ``templates`` (R, 7) origin-centred boxes (yaw-major, then size) and
    ``template_corners`` (R, 8, 3) their corners.
    """

    rect: np.ndarray
    points: np.ndarray
    centres: np.ndarray
    templates: np.ndarray
    template_corners: np.ndarray


def quantile_sorted(values: np.ndarray, q: float) -> float:
    """Linear-interpolation quantile (numpy/torch default) of an already sorted 1D array."""
    pos = q * (values.size - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, values.size - 1)
    return float(values[lo] + (values[hi] - values[lo]) * (pos - lo))


def prepare(view: CameraView, rect: np.ndarray, prior_lwh: np.ndarray, params: FnPParams) -> SearchSetup | None:
    """Steps 1-3: the in-rect points, the clamped frustum and the candidate centres / templates.

    Returns None when no point projects into ``rect`` (FnP drops such detections).
    """
    rect = np.asarray(rect, dtype=np.float64)
    inside = np.flatnonzero(view.in_rect(rect))
    if inside.size == 0:
        return None
    depth = np.sort(view.depth[inside])
    points = view.xyz[inside]
    q_lo, q_hi = params.depth_quantiles
    near = max(quantile_sorted(depth, q_lo), params.frustum_depth[0])
    far = min(quantile_sorted(depth, q_hi), params.frustum_depth[1])
    corners = frustum_corners(rect, near, far, view)
    if params.clamp_frustum:
        lo = np.maximum(points.min(axis=0), corners.min(axis=0))
        hi = np.minimum(points.max(axis=0), corners.max(axis=0))
        corners = np.minimum(np.maximum(corners, lo), hi)  # torch.clamp semantics when lo > hi
    near_c = corners[:4].sum(axis=0) / 4.0
    far_c = corners[4:].sum(axis=0) / 4.0
    centres = near_c[None] + (far_c - near_c)[None] * _depth_steps(params.num_depths)[:, None]
    templates, template_corners = box_templates(tuple(float(v) for v in prior_lwh), params)
    return SearchSetup(rect, points, centres, templates, template_corners)


@lru_cache(maxsize=64)
def _depth_steps(num: int) -> np.ndarray:
    return np.linspace(0.0, 1.0, num)


@lru_cache(maxsize=256)
def box_templates(prior_lwh: tuple[float, float, float], params: FnPParams) -> tuple[np.ndarray, np.ndarray]:
    """Origin-centred candidate boxes (num_yaws * num_sizes, 7), in FnP's (yaw, size) order, and
    their corners (R, 8, 3). Cached per (prior, params); treat the arrays as read-only."""
    yaws = np.linspace(params.yaw_range[0], params.yaw_range[1], params.num_yaws)
    scales = np.asarray(params.size_scales, dtype=np.float64)
    out = np.zeros((yaws.size, scales.size, 7))
    out[..., 3:6] = scales[None, :, None] * np.asarray(prior_lwh, dtype=np.float64)[None, None]
    out[..., 6] = yaws[:, None]
    out = out.reshape(-1, 7)
    return out, box_corners_elementwise(out)


def _norm3(v: np.ndarray) -> np.ndarray:
    return np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2 + v[..., 2] ** 2)


def search_vectorised(setups: list[SearchSetup], view: CameraView, params: FnPParams) -> list[FnPResult | None]:
    """Steps 3-6 for the detections of one camera: candidate generation, push-back, range gate,
    projection and IoU run batched over all candidates of all ``setups``; each detection's
    surviving candidates are then counted in one points-in-boxes call. None marks a detection
    whose candidates all failed a gate."""
    if not setups:
        return []
    boxes, corners, owner, rects = [], [], [], []
    for k, st in enumerate(setups):
        d, r = st.centres.shape[0], st.templates.shape[0]
        b = np.broadcast_to(st.templates, (d, r, 7)).copy()
        b[..., :3] += st.centres[:, None, :]
        boxes.append(b.reshape(d * r, 7))
        corners.append((st.template_corners[None] + st.centres[:, None, None, :]).reshape(d * r, 8, 3))
        owner.append(np.full(d * r, k))
        rects.append(np.broadcast_to(st.rect, (d * r, 4)))
    boxes, corners = np.concatenate(boxes), np.concatenate(corners)
    owner, rects = np.concatenate(owner), np.concatenate(rects)
    front = soft_front(corners, params.front_temperature)
    shift = boxes[:, :3] - front
    boxes[:, :3] += shift
    corners = corners + shift[:, None, :]
    ok = _norm3(front) < params.max_range
    iou = np.zeros(boxes.shape[0])
    if ok.any():
        iou[ok] = iou_2d_paired(project_corners_rect(corners[ok], view.camera), rects[ok])
    ok &= iou > params.min_projected_iou
    results: list[FnPResult | None] = [None] * len(setups)
    bounds = np.searchsorted(owner, np.arange(len(setups) + 1))
    for k, st in enumerate(setups):
        sel = bounds[k] + np.flatnonzero(ok[bounds[k] : bounds[k + 1]])
        if sel.size == 0:
            continue
        cand, cand_iou = boxes[sel], iou[sel]
        counts = points_in_boxes_roiaware(st.points, cand).sum(axis=1)
        score = params.density_weight * (counts / (counts.max() + 1e-8)) + params.iou_weight * cand_iou
        best = int(np.argmax(score))
        results[k] = FnPResult(cand[best].copy(), float(score[best]), float(cand_iou[best]), int(counts[best]),
                               int(sel.size))
    return results


def search_loop(setup: SearchSetup, view: CameraView, params: FnPParams) -> FnPResult | None:
    """Reference: the original per-candidate loop (one points-in-box call per candidate box)."""
    kept_boxes, kept_ious, kept_counts = [], [], []
    for centre in setup.centres:
        for template, template_corners in zip(setup.templates, setup.template_corners):
            box = template.copy()
            box[:3] += centre
            corners = template_corners[None] + centre[None, None, :]
            front = soft_front(corners, params.front_temperature)
            shift = box[:3] - front[0]
            box[:3] += shift
            corners = corners + shift[None, None, :]
            f = front[0]
            if not _norm3(f) < params.max_range:
                continue
            iou = float(iou_2d(project_corners_rect(corners, view.camera), setup.rect[None])[0, 0])
            if not iou > params.min_projected_iou:
                continue
            count = int(points_in_boxes_roiaware(setup.points, box[None])[0].sum())
            kept_boxes.append(box)
            kept_ious.append(iou)
            kept_counts.append(count)
    if not kept_boxes:
        return None
    max_count = max(kept_counts)
    best, best_score = -1, -np.inf
    for i, (iou, count) in enumerate(zip(kept_ious, kept_counts)):
        score = params.density_weight * (count / (max_count + 1e-8)) + params.iou_weight * iou
        if score > best_score:
            best, best_score = i, score
    return FnPResult(kept_boxes[best], float(best_score), kept_ious[best], kept_counts[best], len(kept_boxes))


def lift_camera(
    view: CameraView, rects: np.ndarray, priors_lwh: np.ndarray, params: FnPParams, loop: bool = False
) -> list[FnPResult | None]:
    """GBS for the detections of one camera: ``rects`` (N, 4) pixels, ``priors_lwh`` (N, 3) metres.

    Returns one result per detection (None: dropped, as FnP does). ``loop=True`` runs the
    per-candidate reference implementation instead.
    """
    setups = [prepare(view, rect, prior, params) for rect, prior in zip(rects, priors_lwh)]
    if loop:
        return [None if st is None else search_loop(st, view, params) for st in setups]
    live = [k for k, st in enumerate(setups) if st is not None]
    out: list[FnPResult | None] = [None] * len(setups)
    for k, res in zip(live, search_vectorised([setups[k] for k in live], view, params)):
        out[k] = res
    return out
