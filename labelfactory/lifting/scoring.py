"""Vectorised evidence terms for scoring candidate 3D boxes against LiDAR points and 2D boxes.

Every function takes ``M`` candidate boxes ``(M, 7)`` (box convention of
:mod:`labelfactory.geometry.boxes`) and returns one value per candidate (or an ``(M, P)`` matrix
for per-point terms), so a whole candidate set is scored in a few array operations.

* :func:`projected_rects` - image rectangle of the in-image part of each box's silhouette
  (:func:`projected_rects_multi`: boxes of several cameras, :class:`CameraStack`, in one call).
* :func:`visibility_gain` - how well each box explains each LiDAR return as seen from the
  sensor: support on the sensor-facing surface, refutation when the return lies deep inside, is
  seen *through* the box, or occludes it (free-space evidence); :func:`visibility_gain_xyz` is
  its points-major, float32-capable form.
* :func:`inside` - membership with a margin.
"""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True)
class CameraStack:
    """The parameters of several cameras stacked, so boxes of different cameras are projected in
    one call: ``K`` (C, 3, 3), ``lidar2cam`` (C, 4, 4), ``size`` (C, 2) pixels (width, height)."""

    cameras: tuple[Camera, ...]
    K: np.ndarray
    lidar2cam: np.ndarray
    size: np.ndarray
    _projection: np.ndarray | None = None

    @classmethod
    def of(cls, cameras: tuple[Camera, ...] | list[Camera]) -> "CameraStack":
        cams = tuple(cameras)
        return cls(cams, np.stack([np.asarray(c.K, dtype=np.float64) for c in cams]).reshape(-1, 3, 3),
                   np.stack([np.asarray(c.lidar2cam, dtype=np.float64) for c in cams]).reshape(-1, 4, 4),
                   np.array([[float(c.width), float(c.height)] for c in cams]).reshape(-1, 2))

    @property
    def projection(self) -> np.ndarray:
        """(C, 3, 4) ``K @ lidar2cam[:3]``: homogeneous pixels ``(u d, v d, d)`` of lidar points
        (``K``'s last row is ``(0, 0, 1)``, so the last row is the camera depth)."""
        if self._projection is None:
            object.__setattr__(self, "_projection", self.K @ self.lidar2cam[:, :3])
        return self._projection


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
    return projected_rects_multi(boxes, CameraStack.of((camera,)), np.zeros(boxes.shape[0], dtype=np.int64), near)


def projected_rects_multi(boxes: np.ndarray, cameras: CameraStack, which: np.ndarray,
                          near: float = MIN_DEPTH, exact: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """:func:`projected_rects` of boxes ``(M, 7)`` each in its own camera ``cameras[which[i]]``.

    ``exact=False`` skips the clipping of boxes cut by the image border in front of the camera:
    their rectangle is the corner rectangle clipped to the image, which contains the exact one
    (a cheap estimate; boxes crossing the near plane are still clipped exactly)."""
    m = boxes.shape[0]
    rects = np.zeros((m, 4))
    valid = np.zeros(m, dtype=bool)
    if m == 0:
        return rects, valid
    which = np.asarray(which, dtype=np.int64)
    u, v, z = _corner_pixels(boxes, cameras.projection[which])  # (8, M) each
    nearest = z.min(axis=0)
    front = nearest >= near
    if front.all():
        rects, valid = _rects_in_image(u, v, cameras.size[which], exact)
    elif front.any():
        rects[front], valid[front] = _rects_in_image(u[:, front], v[:, front], cameras.size[which[front]], exact)
    part = np.flatnonzero(~front & (z.max(axis=0) >= near))
    for c in np.unique(which[part]):
        sel = part[which[part] == c]
        cam = cameras.cameras[c]
        rects[sel], valid[sel] = box_to_image_rect(boxes[sel], cam.K, cam.lidar2cam, cam.width, cam.height, near)
    valid &= (rects[:, 2] > rects[:, 0]) & (rects[:, 3] > rects[:, 1])
    rects[~valid] = 0.0
    return rects, valid


def _corner_pixels(boxes: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates ``u, v`` and camera depth ``z`` of the 8 corners of boxes (M, 7), each
    (8, M) (corner-major, corner order of :func:`labelfactory.geometry.boxes.box_corners`; depth
    clamped to ``MIN_DEPTH`` before dividing, so only meaningful where ``z >= MIN_DEPTH``).
    ``P`` (M, 3, 4): the projection matrix of each box's camera (:attr:`CameraStack.projection`).
    The bottom and top corners share their BEV position, so each row of ``P`` is applied to 4 BEV
    corners and 2 heights."""
    c = np.cos(boxes[:, 6])
    s = np.sin(boxes[:, 6])
    lx = _SIGN_X[0, :4, None] * boxes[:, 3]  # (4, M)
    ly = _SIGN_Y[0, :4, None] * boxes[:, 4]
    x = lx * c - ly * s + boxes[:, 0]
    y = lx * s + ly * c + boxes[:, 1]
    z_lo = boxes[:, 2] - boxes[:, 5] / 2.0
    z_hi = boxes[:, 2] + boxes[:, 5] / 2.0
    rows = []
    for r in range(3):
        bev = P[:, r, 0] * x + P[:, r, 1] * y + P[:, r, 3]
        rows.append(np.concatenate([bev + P[:, r, 2] * z_lo, bev + P[:, r, 2] * z_hi], axis=0))
    d = np.maximum(rows[2], MIN_DEPTH)
    return rows[0] / d, rows[1] / d, rows[2]


def _rects_in_image(u: np.ndarray, v: np.ndarray, size: np.ndarray,
                    exact: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of (projected box ∩ image) from the 8 projected corners ``u, v`` (8, M) and
    each box's image ``size`` (M, 2) (width, height); ``exact=False``: the corner rectangle
    clipped to the image for boxes cut by the border."""
    width, height = size[:, 0], size[:, 1]
    lo = np.stack([u.min(axis=0), v.min(axis=0)], axis=1)
    hi = np.stack([u.max(axis=0), v.max(axis=0)], axis=1)
    rects = np.concatenate([lo, hi], axis=1)
    inside = (lo[:, 0] >= 0) & (lo[:, 1] >= 0) & (hi[:, 0] <= width) & (hi[:, 1] <= height)
    valid = inside.copy()
    cut = np.flatnonzero(~inside & (hi[:, 0] > 0) & (hi[:, 1] > 0) & (lo[:, 0] < width) & (lo[:, 1] < height))
    if cut.size and exact:
        uv = np.stack([u[:, cut].T, v[:, cut].T], axis=-1)  # (C, 8, 2)
        rects[cut], valid[cut] = _clipped_rects(uv, lo[cut], hi[cut], size[cut])
    elif cut.size:
        valid[cut] = True
    rects[:, [0, 2]] = np.clip(rects[:, [0, 2]], 0.0, width[:, None])
    rects[:, [1, 3]] = np.clip(rects[:, [1, 3]], 0.0, height[:, None])
    return rects, valid


def _clipped_rects(q: np.ndarray, lo: np.ndarray, hi: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rectangles of boxes cut by the image border: corners ``q`` (C, 8, 2), their bounds ``lo``,
    ``hi`` (C, 2), image ``size`` (C, 2). Returns rects (C, 4) (unclipped) and valid (C,)."""
    width, height = size[:, 0:1], size[:, 1:2]
    # Edges clipped to the image (Liang-Barsky on every edge at once).
    p0, p1 = q[:, _EDGE_A], q[:, _EDGE_B]  # (C, 12, 2)
    d = p1 - p0
    t0 = np.zeros(p0.shape[:2])
    t1 = np.ones(p0.shape[:2])
    for axis, bound_hi in ((0, width), (1, height)):
        for bound, sign in ((0.0, -1.0), (bound_hi, 1.0)):
            num = sign * (bound - p0[..., axis])  # distance to the boundary, >= 0 inside
            den = sign * d[..., axis]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = num / den
            t0 = np.where(den < 0, np.maximum(t0, t), t0)  # entering
            t1 = np.where(den > 0, np.minimum(t1, t), t1)  # leaving
            t1 = np.where((den == 0) & (num < 0), -1.0, t1)  # parallel and outside
    seen = t1 >= t0
    a = p0 + t0[..., None] * d
    b = p0 + t1[..., None] * d
    pts = np.concatenate([a, b], axis=1)  # (C, 24, 2)
    ok = np.concatenate([seen, seen], axis=1)
    # Image corners covered by a projected face (convex quads; either orientation): only boxes
    # whose corner bounding box contains an image corner can cover one.
    zero = np.zeros_like(width)
    corners = np.stack([np.concatenate([zero, width, width, zero], axis=1),
                        np.concatenate([zero, zero, height, height], axis=1)], axis=-1)  # (C, 4, 2)
    covered = np.zeros((q.shape[0], 4), dtype=bool)
    maybe = np.flatnonzero(((lo[:, 0] < 0) | (hi[:, 0] > width[:, 0])) & ((lo[:, 1] < 0) | (hi[:, 1] > height[:, 0])))
    if maybe.size:
        quads = q[maybe][:, _BOX_FACES]  # (C', 6, 4, 2)
        e = np.roll(quads, -1, axis=2) - quads
        rel = corners[maybe][:, None, None, :, :] - quads[:, :, :, None, :]  # (C', 6, 4, 4 corners, 2)
        cross = e[..., None, 0] * rel[..., 1] - e[..., None, 1] * rel[..., 0]
        covered[maybe] = ((cross >= 0).all(axis=2) | (cross <= 0).all(axis=2)).any(axis=1)
    pts = np.concatenate([pts, corners], axis=1)
    ok = np.concatenate([ok, covered], axis=1)
    lo_c = np.where(ok[..., None], pts, np.inf).min(axis=1)
    hi_c = np.where(ok[..., None], pts, -np.inf).max(axis=1)
    return np.concatenate([lo_c, hi_c], axis=1), ok.any(axis=1)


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

    Returns ``gain`` (M, P) and ``surface`` (M, P) bool (``gain > 0``), computed in float32 when
    ``points`` is float32 (float64 otherwise). See :func:`visibility_gain_xyz` for the
    structure-of-arrays form the search uses.
    """
    m, n = boxes.shape[0], points.shape[-2]
    if m == 0 or n == 0:
        return np.zeros((m, n)), np.zeros((m, n), dtype=bool)
    if points.ndim == 2:  # shared by every box: (P, 1) planes
        px, py, pz = points[:, 0:1], points[:, 1:2], points[:, 2:3]
    else:
        px, py, pz = (np.ascontiguousarray(points[..., a].T) for a in range(3))
    gain = visibility_gain_xyz(px, py, pz, boxes, sigma, offset, floor, through_weight, occluder_weight, band,
                               origin).T
    return gain, gain > 0.0


def visibility_gain_xyz(
    px: np.ndarray,
    py: np.ndarray,
    pz: np.ndarray,
    boxes: np.ndarray,
    sigma: float,
    offset: float = 0.0,
    floor: float = 1.0,
    through_weight: float = 1.0,
    occluder_weight: float | np.ndarray = 0.0,
    band: float | np.ndarray = 0.0,
    origin: np.ndarray | None = None,
    ray_length: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`visibility_gain` in the points-major layout the search uses: coordinates as separate
    planes ``px, py, pz``, each (P, M) (column i: the points of box i) or (P, 1) (shared);
    ``ray_length`` (same shape) optionally gives ``|p - origin|``; ``occluder_weight`` and
    ``band`` may be per-box arrays (M,). Returns ``gain`` (P, M) in the dtype of ``px``.

    Points-major, every per-box constant is a row that broadcasts along the contiguous last axis
    (numpy's inner loops run over the M boxes, not over a handful of points). The box frame is
    mirrored per box so that the sensor lies on the + side of every axis (``q = sign * local``):
    the box's sensor-facing faces are then its + faces, which turns the per-box case analysis into
    constants.
    """
    dt = np.float32 if px.dtype == np.float32 else np.float64
    b = np.asarray(boxes, dtype=np.float64)
    m = b.shape[0]
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    ox, oy, oz = o[0] - b[:, 0], o[1] - b[:, 1], o[2] - b[:, 2]
    o_loc = (ox * c + oy * s, -ox * s + oy * c, oz)
    sign = [np.where(oa >= 0.0, 1.0, -1.0) for oa in o_loc]
    sensor = [np.abs(oa) for oa in o_loc]  # the sensor in the mirrored frame, >= 0 on every axis
    half = (b[:, 3] / 2.0, b[:, 4] / 2.0, b[:, 5] / 2.0)
    facing = [sa > ha for sa, ha in zip(sensor, half)]  # the sensor is outside these slabs

    def row(v: np.ndarray) -> np.ndarray:  # (M,) per-box constant in the working dtype
        return v.astype(dt, copy=False)

    # q_a = sign_a * local_a, written as an affine map of the lidar coordinates.
    sx, sy, sz = sign
    qx = px * row(sx * c)
    qx += py * row(sx * s)
    qx -= row(sx * (b[:, 0] * c + b[:, 1] * s))
    qy = py * row(sy * c)
    qy -= px * row(sy * s)
    qy -= row(sy * (-b[:, 0] * s + b[:, 1] * c))
    qz = pz * row(sz)
    qz -= row(sz * b[:, 2])
    q = (qx, qy, qz)
    h = [row(ha) for ha in half]
    excess = []
    for qa, ha in zip(q, h):
        e = np.abs(qa)
        e -= ha
        excess.append(e)
    worst = np.maximum(excess[0], excess[1])
    is_in = np.maximum(worst, excess[2], out=worst) <= 0.0
    outside = ~is_in
    # Depth below the nearest sensor-facing (+) face; inf without one (sensor inside the box).
    face = [row(np.where(f, ha, np.inf)) for f, ha in zip(facing, half)]
    depth = face[0] - qx
    np.minimum(depth, face[1] - qy, out=depth)
    np.minimum(depth, face[2] - qz, out=depth)
    # In front: on the sensor side of every facing slab and within every other slab.
    reach = qx + h[0]
    np.minimum(reach, qy + h[1], out=reach)
    np.minimum(reach, qz + h[2], out=reach)
    open_side = [row(np.where(f, np.inf, 0.0)) for f in facing]
    spill = excess[0] - open_side[0]
    np.maximum(spill, excess[1] - open_side[1], out=spill)
    np.maximum(spill, excess[2] - open_side[2], out=spill)
    front = (reach >= 0.0) & (spill <= 0.0) & outside
    if front.any():
        dist2 = np.zeros_like(qx)
        for e in excess:
            pos = np.maximum(e, 0.0)
            pos *= pos
            dist2 += pos
        np.sqrt(dist2, out=dist2)
        depth = np.where(front, -dist2, depth)
    delta = row(np.minimum(offset, np.minimum(b[:, 3], b[:, 4]) / 2.0))
    with np.errstate(invalid="ignore"):
        fit = depth - delta
        np.abs(fit, out=fit)
        fit -= row(np.asarray(band, dtype=np.float64) * np.minimum(offset, np.minimum(b[:, 3], b[:, 4]) / 2.0))
        np.maximum(fit, 0.0, out=fit)
        fit *= dt(-1.0 / sigma)
        fit += dt(1.0)
    gain = np.where(is_in, np.maximum(fit, dt(-floor)), np.where(front, np.maximum(fit, 0.0), dt(0.0)))
    if not outside.any():
        return gain
    # Along each ray (t = 0 sensor, t = 1 the return): where it enters and leaves the box.
    t_in = t_out = None
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for qa, sa, ha in zip(q, sensor, half):
            inv = qa - row(sa)
            np.reciprocal(inv, out=inv)
            t1 = inv * row(-ha - sa)
            inv *= row(ha - sa)  # t2
            lo = np.fmin(t1, inv)
            hi = np.fmax(t1, inv, out=t1)
            t_in = np.maximum(lo, 0.0, out=lo) if t_in is None else np.maximum(t_in, lo, out=t_in)
            t_out = hi if t_out is None else np.minimum(t_out, hi, out=t_out)
    if ray_length is None:
        ray_length = np.sqrt(np.square(px - dt(o[0])) + np.square(py - dt(o[1])) + np.square(pz - dt(o[2])))
    # Seen through: the segment sensor -> return crosses the box. (A return at the sensor itself,
    # e.g. padding, gives inf * 0 = NaN here, which no comparison below accepts.)
    with np.errstate(invalid="ignore"):
        chord = np.minimum(t_out, 1.0)
        chord -= t_in
        chord *= ray_length
        through = (chord > 0.0) & outside & ~front
        chord *= dt(1.0 / sigma)
        np.minimum(chord, 1.0, out=chord)
        chord *= dt(-through_weight)
        gain = np.where(through, chord, gain)
        occluder = np.broadcast_to(np.asarray(occluder_weight, dtype=np.float64), (m,))
        if np.any(occluder > 0.0):
            # Occluder: a return more than sigma in front of the box whose ray goes on into it.
            gap = t_in - 1.0
            gap *= ray_length
            occludes = (gap > sigma) & (t_out > t_in) & outside & ~through & (occluder > 0.0)
            gain = np.where(occludes, row(-occluder), gain)
    return gain
