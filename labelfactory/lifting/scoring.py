"""Vectorised evidence terms for scoring candidate 3D boxes against LiDAR points and 2D boxes.

Every function takes ``M`` candidate boxes ``(M, 7)`` (box convention of
:mod:`labelfactory.geometry.boxes`) and returns one value per candidate (or an ``(M, P)`` matrix
for per-point terms), so a whole candidate set is scored in a few array operations.

* :func:`projected_rects` - image rectangle of the in-image part of each box's silhouette.
* :func:`visibility_gain` - how well each box explains each LiDAR return as seen from the
  sensor: support on the sensor-facing surface, refutation when the return lies deep inside, is
  seen *through* the box, or occludes it (free-space evidence).
* :func:`inside` - membership with a margin.
"""

from __future__ import annotations

import numpy as np

from labelfactory.data.frame import Camera
from labelfactory.geometry.boxes import BOX_EDGES
from labelfactory.geometry.projection import MIN_DEPTH, box_to_image_rect

_EDGE_A = np.array([a for a, _ in BOX_EDGES])
_EDGE_B = np.array([b for _, b in BOX_EDGES])
_SIGN_X = np.array([[0.5, 0.5, -0.5, -0.5, 0.5, 0.5, -0.5, -0.5]])
_SIGN_Y = np.array([[-0.5, 0.5, 0.5, -0.5, -0.5, 0.5, 0.5, -0.5]])
_SIGN_Z = np.array([[-0.5, -0.5, -0.5, -0.5, 0.5, 0.5, 0.5, 0.5]])
# Faces as corner cycles (corner order of labelfactory.geometry.boxes).
_BOX_FACES = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [3, 0, 4, 7]])


def projected_rects(boxes: np.ndarray, camera: Camera, near: float = MIN_DEPTH) -> tuple[np.ndarray, np.ndarray]:
    """Image rectangles of boxes ``(M, 7)``: the bounding box of the part of each box's silhouette
    inside the image (nuScenes ``post_process_coords`` semantics, how dataset 2D boxes are made).

    Boxes in front of the camera are handled in closed form: the rectangle of (silhouette ∩ image)
    is the bounding box of the box edges clipped to the image (Liang-Barsky) and of the image
    corners covered by a projected face. Boxes crossing the near plane go through the exact
    polygon clipping of :func:`labelfactory.geometry.projection.box_to_image_rect`. Returns
    ``rects (M, 4)`` and ``valid (M,)`` (False: behind the camera or no area inside the image;
    zero rect).
    """
    m = boxes.shape[0]
    rects = np.zeros((m, 4))
    valid = np.zeros(m, dtype=bool)
    if m == 0:
        return rects, valid
    u, v, z = _corner_pixels(boxes, camera)  # (M, 8) each
    ahead = z >= near
    front = ahead.all(axis=1)
    if front.any():
        uv = np.stack([u[front], v[front]], axis=-1)
        rects[front], valid[front] = _rects_in_image(uv, float(camera.width), float(camera.height))
    part = ~front & ahead.any(axis=1)
    if part.any():
        rects[part], valid[part] = box_to_image_rect(boxes[part], camera.K, camera.lidar2cam,
                                                     camera.width, camera.height, near)
    valid &= (rects[:, 2] > rects[:, 0]) & (rects[:, 3] > rects[:, 1])
    rects[~valid] = 0.0
    return rects, valid


def _corner_pixels(boxes: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates ``u, v`` and camera depth ``z`` of the 8 corners of boxes (M, 7), each
    (M, 8), corner order of :func:`labelfactory.geometry.boxes.box_corners` (depth clamped to
    ``MIN_DEPTH`` before dividing; only meaningful where ``z >= MIN_DEPTH``)."""
    c = np.cos(boxes[:, 6:7])
    s = np.sin(boxes[:, 6:7])
    lx = boxes[:, 3:4] * _SIGN_X
    ly = boxes[:, 4:5] * _SIGN_Y
    x = lx * c - ly * s + boxes[:, 0:1]
    y = lx * s + ly * c + boxes[:, 1:2]
    zz = boxes[:, 5:6] * _SIGN_Z + boxes[:, 2:3]
    T, K = camera.lidar2cam, camera.K
    cx = T[0, 0] * x + T[0, 1] * y + T[0, 2] * zz + T[0, 3]
    cy = T[1, 0] * x + T[1, 1] * y + T[1, 2] * zz + T[1, 3]
    cz = T[2, 0] * x + T[2, 1] * y + T[2, 2] * zz + T[2, 3]
    d = np.maximum(cz, MIN_DEPTH)
    u = (K[0, 0] * cx + K[0, 1] * cy + K[0, 2] * cz) / d
    v = (K[1, 0] * cx + K[1, 1] * cy + K[1, 2] * cz) / d
    return u, v, cz


def _rects_in_image(uv: np.ndarray, width: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of (projected box ∩ image) from the 8 projected corners ``uv`` (M, 8, 2)."""
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    rects = np.concatenate([lo, hi], axis=1)
    inside = (lo[:, 0] >= 0) & (lo[:, 1] >= 0) & (hi[:, 0] <= width) & (hi[:, 1] <= height)
    valid = inside.copy()
    cut = np.flatnonzero(~inside & (hi[:, 0] > 0) & (hi[:, 1] > 0) & (lo[:, 0] < width) & (lo[:, 1] < height))
    if cut.size == 0:
        return rects, valid
    q = uv[cut]
    # Edges clipped to the image (Liang-Barsky on every edge at once).
    p0, p1 = q[:, _EDGE_A], q[:, _EDGE_B]  # (C, 12, 2)
    d = p1 - p0
    t0 = np.zeros(p0.shape[:2])
    t1 = np.ones(p0.shape[:2])
    for axis, size in ((0, width), (1, height)):
        for bound, sign in ((0.0, -1.0), (size, 1.0)):
            num = sign * (bound - p0[..., axis])  # distance to the boundary, >= 0 inside
            den = sign * d[..., axis]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = num / den
            entering = den < 0
            leaving = den > 0
            t0 = np.where(entering, np.maximum(t0, t), t0)
            t1 = np.where(leaving, np.minimum(t1, t), t1)
            t1 = np.where((den == 0) & (num < 0), -1.0, t1)  # parallel and outside
    seen = t1 >= t0
    a = p0 + t0[..., None] * d
    b = p0 + t1[..., None] * d
    pts = np.concatenate([a, b], axis=1)  # (C, 24, 2)
    ok = np.concatenate([seen, seen], axis=1)
    # Image corners covered by a projected face (convex quads; either orientation): only boxes
    # whose corner bounding box contains an image corner can cover one.
    corners = np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])
    covered = np.zeros((cut.size, 4), dtype=bool)
    lo_q, hi_q = lo[cut], hi[cut]
    maybe = np.flatnonzero(((lo_q[:, 0] < 0) | (hi_q[:, 0] > width)) & ((lo_q[:, 1] < 0) | (hi_q[:, 1] > height)))
    if maybe.size:
        quads = q[maybe][:, _BOX_FACES]  # (C', 6, 4, 2)
        e = np.roll(quads, -1, axis=2) - quads
        rel = corners[None, None, None, :, :] - quads[:, :, :, None, :]  # (C', 6, 4, 4 corners, 2)
        cross = e[..., None, 0] * rel[..., 1] - e[..., None, 1] * rel[..., 0]
        covered[maybe] = ((cross >= 0).all(axis=2) | (cross <= 0).all(axis=2)).any(axis=1)
    pts = np.concatenate([pts, np.broadcast_to(corners, (cut.size, 4, 2))], axis=1)
    ok = np.concatenate([ok, covered], axis=1)
    lo_c = np.where(ok[..., None], pts, np.inf).min(axis=1)
    hi_c = np.where(ok[..., None], pts, -np.inf).max(axis=1)
    rects[cut] = np.concatenate([lo_c, hi_c], axis=1)
    valid[cut] = ok.any(axis=1)
    rects[:, [0, 2]] = np.clip(rects[:, [0, 2]], 0.0, width)
    rects[:, [1, 3]] = np.clip(rects[:, [1, 3]], 0.0, height)
    return rects, valid


def to_local(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Points in each box's frame, ``(M, P, 3)``; ``points`` is ``(P, 3)`` (shared by all boxes) or
    ``(M, P, 3)`` (one point set per box)."""
    d = (points[None] if points.ndim == 2 else points) - boxes[:, None, :3]
    c = np.cos(boxes[:, 6])[:, None]
    s = np.sin(boxes[:, 6])[:, None]
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c, d[..., 2]], axis=-1)


def inside(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Bool ``(M, P)``: point within ``margin`` metres of the inside of each box (closed);
    ``points`` (P, 3) or (M, P, 3) as in :func:`to_local`."""
    if points.shape[-2] == 0 or boxes.shape[0] == 0:
        return np.zeros((boxes.shape[0], points.shape[-2]), dtype=bool)
    local = to_local(points, boxes)
    return np.all(np.abs(local) <= boxes[:, None, 3:6] / 2.0 + margin, axis=-1)


def visibility_gain(
    points: np.ndarray,
    boxes: np.ndarray,
    sigma: float,
    offset: float = 0.0,
    floor: float = 1.0,
    through_weight: float = 1.0,
    occluder_weight: float = 0.0,
    band: float = 0.0,
    origin: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """How well each box explains each LiDAR return, as seen from the sensor at ``origin``.

    ``points`` (P, 3) or (M, P, 3) (see :func:`to_local`), ``boxes`` (M, 7). A return of the
    object is expected about ``delta = min(offset, min(l, w) / 2)`` inside the box's nearest
    sensor-facing face (annotated boxes enclose mirrors, limbs and rounded bodies; a pedestrian's
    returns lie near the box centre), anywhere within ``band * delta`` of that. With ``s`` the
    signed depth of a return below that face (negative in front of it) and ``e = max(|s - delta|
    - band * delta, 0)``:

    * inside the box: ``max(1 - e / sigma, -floor)`` (a return deep inside says the box sticks
      out in front of the surface the sensor hit);
    * in front of a sensor-facing face: ``max(1 - e / sigma, 0)``;
    * outside, its ray crossing the box first (seen through it): ``-through_weight *
      min(chord / sigma, 1)``;
    * outside, more than ``sigma`` in front of the box on a ray that continues into it (an
      occluder of the box): ``-occluder_weight`` (a 2D detection sees its object as the
      front-most surface in its box);
    * anything else: 0.

    Returns ``gain`` (M, P) and ``surface`` (M, P) bool (``gain > 0``).
    """
    m, n = boxes.shape[0], points.shape[-2]
    if m == 0 or n == 0:
        return np.zeros((m, n)), np.zeros((m, n), dtype=bool)
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    # Everything per axis as (M, P) arrays: reductions over a length-3 axis are slow in numpy.
    pts = points[None] if points.ndim == 2 else points
    c = np.cos(boxes[:, 6])[:, None]
    s = np.sin(boxes[:, 6])[:, None]
    dx, dy = pts[..., 0] - boxes[:, None, 0], pts[..., 1] - boxes[:, None, 1]
    p_loc = (dx * c + dy * s, -dx * s + dy * c, pts[..., 2] - boxes[:, None, 2])
    ox, oy = o[0] - boxes[:, None, 0], o[1] - boxes[:, None, 1]
    o_loc = (ox * c + oy * s, -ox * s + oy * c, o[2] - boxes[:, None, 2])  # (M, 1) each
    half = (boxes[:, None, 3] / 2.0, boxes[:, None, 4] / 2.0, boxes[:, None, 5] / 2.0)
    sign = [np.where(oa >= 0.0, 1.0, -1.0) for oa in o_loc]
    facing = [np.abs(oa) > ha for oa, ha in zip(o_loc, half)]  # the sensor is outside these faces
    excess = [np.abs(pa) - ha for pa, ha in zip(p_loc, half)]
    within = [e <= 0.0 for e in excess]
    is_in = within[0] & within[1] & within[2]
    # Depth below the nearest sensor-facing face: >= 0 inside, minus the distance in front.
    below = [np.where(f, ha - sa * pa, np.inf) for f, ha, sa, pa in zip(facing, half, sign, p_loc)]
    depth = np.minimum(np.minimum(below[0], below[1]), below[2])
    ahead = [w | (f & (sa * pa > 0.0)) for w, f, sa, pa in zip(within, facing, sign, p_loc)]
    front = ~is_in & ahead[0] & ahead[1] & ahead[2]
    pos = [np.maximum(e, 0.0) for e in excess]
    depth = np.where(front, -np.sqrt(pos[0] ** 2 + pos[1] ** 2 + pos[2] ** 2), depth)
    delta = np.minimum(offset, np.minimum(boxes[:, 3], boxes[:, 4]) / 2.0)[:, None]
    fit = 1.0 - np.maximum(np.abs(depth - delta) - band * delta, 0.0) / sigma
    gain = np.where(is_in, np.maximum(fit, -floor), np.where(front, np.maximum(fit, 0.0), 0.0))
    # Along each ray (t = 0 sensor, t = 1 the return): where it enters and leaves the box.
    outside = ~is_in
    if outside.any():
        t_in = np.zeros(gain.shape)
        t_out = np.full(gain.shape, np.inf)
        length2 = np.zeros(gain.shape)
        for pa, oa, ha in zip(p_loc, o_loc, half):
            d = pa - oa
            length2 += d * d
            d = np.where(np.abs(d) < 1e-9, 1e-9, d)
            t1 = (-ha - oa) / d
            t2 = (ha - oa) / d
            t_in = np.maximum(t_in, np.minimum(t1, t2))
            t_out = np.minimum(t_out, np.maximum(t1, t2))
        # Seen through: the segment sensor -> return crosses the box.
        chord = np.maximum(np.minimum(t_out, 1.0) - t_in, 0.0) * np.sqrt(length2)
        through = outside & ~front & (chord > 0.0)
        gain = np.where(through, -through_weight * np.minimum(chord / sigma, 1.0), gain)
        if occluder_weight > 0.0:
            # Occluder: a return more than sigma in front of the box whose ray goes on into it.
            gap = (t_in - 1.0) * np.sqrt(length2)
            occludes = outside & ~through & (gap > sigma) & (t_out > t_in)
            gain = np.where(occludes, -occluder_weight, gain)
    return gain, gain > 0.0
