"""Exact overlaps of boxes: rotated BEV area and IoU, 3D IoU, and image-box IoU.

All 3D boxes follow :mod:`labelfactory.geometry.boxes` (``(x, y, z, l, w, h, yaw)``, metres and
radians, z at the centre). Areas are in m², volumes in m³, IoUs are unitless in ``[0, 1]``.

The BEV intersection of two rotated rectangles is computed exactly by Sutherland–Hodgman
clipping, vectorised over pairs: box ``a`` is expressed in the frame of box ``b``, where ``b`` is
the axis-aligned rectangle ``|x| <= l_b/2, |y| <= w_b/2``, and ``a``'s footprint is clipped by
those four half-planes in turn. Unlike OpenPCDet's ``iou3d_cpu`` (see
``docs/heads.md``, "IoU") there is no 1 cm inside-test margin, so identical
boxes give IoU 1, touching boxes 0 and contained boxes the exact area/volume ratio. 3D IoU uses
the BEV overlap *area* times the height overlap (OpenPCDet semantics). Pairs whose circumscribed
BEV circles do not meet or that a separating axis splits, and boxes of zero area/volume, are
never clipped: their overlap is 0.

The polygon primitives (:func:`clip_polygons`, :func:`polygon_areas`) work on batches of
convex polygons of any dimension and are shared with :mod:`labelfactory.geometry.projection`.
"""

from __future__ import annotations

import numpy as np

from labelfactory.errors import DataError
from labelfactory.geometry.boxes import as_boxes

#: Pairs clipped per vectorised batch (bounds temporary memory to a few tens of MB).
PAIR_CHUNK = 16384

# Footprint corner signs (l, w) in counter-clockwise order, matching ``bev_corners``.
_SIGN_L = np.array([1.0, 1.0, -1.0, -1.0])
_SIGN_W = np.array([-1.0, 1.0, 1.0, -1.0])


# --------------------------------------------------------------------------- validation


def validate_boxes(boxes: np.ndarray, name: str = "boxes") -> np.ndarray:
    """``boxes`` as float64 ``(N, 7)``; raises :class:`DataError` on bad shape, NaN/inf or a
    negative size (a single ``(7,)`` box is accepted as ``(1, 7)``)."""
    try:
        b = as_boxes(boxes, name)
    except ValueError as exc:
        raise DataError(str(exc), where=name, fix="pass boxes as an (N, 7) array (x, y, z, l, w, h, yaw)") from None
    if not np.all(np.isfinite(b)):
        bad = np.flatnonzero(~np.all(np.isfinite(b), axis=1))
        raise DataError(f"{bad.size} box(es) have NaN/inf values (first row {int(bad[0])})", where=name,
                        fix="drop or repair non-finite boxes before computing overlaps")
    if np.any(b[:, 3:6] < 0):
        bad = np.flatnonzero(np.any(b[:, 3:6] < 0, axis=1))
        raise DataError(f"{bad.size} box(es) have a negative size (first row {int(bad[0])})", where=name,
                        fix="sizes l, w, h must be >= 0 metres")
    return b


def validate_rects(rects: np.ndarray, name: str = "rects") -> np.ndarray:
    """Image boxes as float64 ``(N, 4)`` ``(x1, y1, x2, y2)`` pixels; raises :class:`DataError` on
    bad shape, NaN/inf or ``x2 < x1`` / ``y2 < y1``."""
    r = np.asarray(rects, dtype=np.float64)
    if r.ndim == 1 and r.shape[0] == 4:
        r = r[None]
    if r.ndim != 2 or r.shape[1] != 4:
        raise DataError(f"image boxes must have shape (N, 4) [x1, y1, x2, y2], got {r.shape}", where=name,
                        fix="pass image boxes as an (N, 4) array of corner pixels")
    if not np.all(np.isfinite(r)):
        raise DataError("image boxes have NaN/inf values", where=name, fix="drop or repair non-finite boxes")
    if np.any(r[:, 2] < r[:, 0]) or np.any(r[:, 3] < r[:, 1]):
        raise DataError("image boxes have x2 < x1 or y2 < y1", where=name,
                        fix="image boxes are (x1, y1, x2, y2) with x1 <= x2 and y1 <= y2; "
                            "convert from (x, y, w, h) first")
    return r


# --------------------------------------------------------------------------- polygon primitives


def clip_polygons(
    poly: np.ndarray, count: np.ndarray, axis: int, limit: np.ndarray | float, sign: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """One Sutherland–Hodgman step: clip K convex polygons to the half-space ``sign * p[axis] <= limit``.

    ``poly`` (K, V, D) vertices in boundary order (rows at or beyond ``count[k]`` are ignored),
    ``count`` (K,) int, ``limit`` scalar or (K,), ``sign`` +1 or -1. Points on the boundary count
    as inside. Returns ``(poly', count')`` with ``poly'`` (K, V', D), ``V' = max(count')``; vertices
    created on the clip line have their ``axis`` coordinate set exactly to ``sign * limit``.
    A convex polygon with n vertices keeps at most n + 1.
    """
    k, v, dim = poly.shape
    if k == 0 or v == 0:
        return np.zeros((k, 0, dim)), np.zeros(k, dtype=np.int64)
    slot = np.arange(v)
    valid = slot < count[:, None]
    nxt = np.where(slot + 1 < count[:, None], slot + 1, 0)
    lim = np.broadcast_to(np.asarray(limit, dtype=np.float64), (k,))[:, None]
    d_p = lim - sign * poly[..., axis]
    d_q = np.take_along_axis(d_p, nxt, axis=1)
    q = np.take_along_axis(poly, nxt[..., None], axis=1)
    p_in, q_in = d_p >= 0, d_q >= 0
    crossing = valid & (p_in != q_in)
    t = np.divide(d_p, d_p - d_q, out=np.zeros_like(d_p), where=crossing)
    inter = poly + t[..., None] * (q - poly)
    inter[..., axis] = np.where(crossing, sign * lim, inter[..., axis])
    # Edge p -> q emits [intersection if it crosses, q if q is inside], in boundary order.
    emitted = np.stack([crossing, valid & q_in], axis=2).reshape(k, 2 * v)
    points = np.stack([inter, q], axis=2).reshape(k, 2 * v, dim)
    new_count = emitted.sum(axis=1)
    out = np.zeros((k, int(new_count.max()), dim))
    rows, cols = np.nonzero(emitted)
    out[rows, (np.cumsum(emitted, axis=1) - 1)[rows, cols]] = points[rows, cols]
    return out, new_count


def polygon_areas(poly: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Unsigned areas of K planar polygons. ``poly`` (K, V, >=2) (x, y used), ``count`` (K,) -> (K,).

    Shoelace formula about each polygon's first vertex (well conditioned far from the origin).
    """
    k, v = poly.shape[:2]
    if k == 0 or v == 0:
        return np.zeros(k)
    slot = np.arange(v)
    valid = slot < count[:, None]
    nxt = np.where(slot + 1 < count[:, None], slot + 1, 0)
    x = poly[..., 0] - poly[:, :1, 0]
    y = poly[..., 1] - poly[:, :1, 1]
    cross = x * np.take_along_axis(y, nxt, axis=1) - np.take_along_axis(x, nxt, axis=1) * y
    return 0.5 * np.abs(np.where(valid, cross, 0.0).sum(axis=1))


# --------------------------------------------------------------------------- pair kernels


def _footprint_in_frame_of(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """BEV corners of boxes ``a`` (K, 7) in the frame of boxes ``b`` (K, 7): (K, 4, 2), CCW."""
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    dx, dy = a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]
    ox, oy = dx * c + dy * s, -dx * s + dy * c
    rel = a[:, 6] - b[:, 6]
    cr, sr = np.cos(rel)[:, None], np.sin(rel)[:, None]
    lx = _SIGN_L * (0.5 * a[:, 3:4])
    ly = _SIGN_W * (0.5 * a[:, 4:5])
    return np.stack([lx * cr - ly * sr + ox[:, None], lx * sr + ly * cr + oy[:, None]], axis=-1)


def _overlap_area_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact BEV intersection areas of paired, validated boxes ``a[k]``, ``b[k]``: (K,) m²."""
    out = np.empty(a.shape[0])
    for start in range(0, a.shape[0], PAIR_CHUNK):
        aa, bb = a[start : start + PAIR_CHUNK], b[start : start + PAIR_CHUNK]
        poly = _footprint_in_frame_of(aa, bb)
        count = np.full(aa.shape[0], 4)
        half_l, half_w = 0.5 * bb[:, 3], 0.5 * bb[:, 4]
        for axis, half, sign in ((0, half_l, 1.0), (0, half_l, -1.0), (1, half_w, 1.0), (1, half_w, -1.0)):
            poly, count = clip_polygons(poly, count, axis, half, sign)
        out[start : start + PAIR_CHUNK] = polygon_areas(poly, count)
    return out


def height_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Overlap of the z-extents (metres, >= 0); broadcasts like ``a[..., 2] - b[..., 2]``."""
    top = np.minimum(a[..., 2] + 0.5 * a[..., 5], b[..., 2] + 0.5 * b[..., 5])
    bottom = np.maximum(a[..., 2] - 0.5 * a[..., 5], b[..., 2] - 0.5 * b[..., 5])
    return np.maximum(top - bottom, 0.0)


def _separated(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for paired footprints (K, 7), (K, 7) -> (K,) bool.

    True when one of the four edge normals separates the rectangles or they only touch: then
    their intersection has zero area.
    """
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    ca, sa = np.cos(a[:, 6]), np.sin(a[:, 6])
    cb, sb = np.cos(b[:, 6]), np.sin(b[:, 6])
    c = np.abs(ca * cb + sa * sb)  # |cos(yaw_b - yaw_a)|
    s = np.abs(sa * cb - ca * sb)  # |sin(yaw_b - yaw_a)|
    hla, hwa, hlb, hwb = 0.5 * a[:, 3], 0.5 * a[:, 4], 0.5 * b[:, 3], 0.5 * b[:, 4]
    sep = np.abs(dx * ca + dy * sa) >= hla + hlb * c + hwb * s
    sep |= np.abs(-dx * sa + dy * ca) >= hwa + hlb * s + hwb * c
    sep |= np.abs(dx * cb + dy * sb) >= hlb + hla * c + hwa * s
    sep |= np.abs(-dx * sb + dy * cb) >= hwb + hla * s + hwa * c
    return sep


def circles_meet(xa, ya, ra, ia, xb, yb, rb, ib) -> np.ndarray:
    """Whether circles ``(xa, ya, ra)[ia]`` and ``(xb, yb, rb)[ib]`` meet (inclusive), (K,) bool.

    Works on 1D columns and index arrays, so screening millions of pairs never gathers whole rows.
    """
    return (xa[ia] - xb[ib]) ** 2 + (ya[ia] - yb[ib]) ** 2 <= (ra[ia] + rb[ib]) ** 2


def may_overlap(a: np.ndarray, b: np.ndarray, use_z: bool) -> np.ndarray:
    """Whether paired boxes (K, 7), (K, 7) can have a positive overlap -> (K,) bool.

    Both boxes have positive area, their circumscribed BEV circles meet, and no separating axis
    exists (with ``use_z`` also: positive heights that overlap). False guarantees a zero
    intersection; True is exact up to touching-within-rounding.
    """
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    ok = (a[:, 0] - b[:, 0]) ** 2 + (a[:, 1] - b[:, 1]) ** 2 <= (ra + rb) ** 2
    ok &= (a[:, 3] * a[:, 4] > 0) & (b[:, 3] * b[:, 4] > 0)
    if use_z:
        ok &= height_overlap(a, b) > 0
    k = np.flatnonzero(ok)
    ok[k] = ~_separated(a[k], b[k])
    return ok


def range_pairs(lo: np.ndarray, hi: np.ndarray, chunk: int = PAIR_CHUNK * 16):
    """Expand per-row column ranges ``[lo[r], hi[r])`` into ``(rows, cols)`` index pairs.

    Yields batches of about ``chunk`` pairs (a row's range is never split), so callers can screen
    millions of candidate pairs in bounded memory.
    """
    counts = np.maximum(hi - lo, 0)
    ends = np.cumsum(counts)
    row = 0
    n = counts.shape[0]
    while row < n:
        base = ends[row] - counts[row]
        stop = max(row + 1, int(np.searchsorted(ends, base + chunk, side="right")))
        c = counts[row:stop]
        total = int(c.sum())
        if total:
            rows = np.repeat(np.arange(row, stop), c)
            offset = np.arange(total) - np.repeat(np.cumsum(c) - c, c)
            yield rows, lo[rows] + offset
        row = stop


def _ratio(inter: np.ndarray, size_a: np.ndarray, size_b: np.ndarray) -> np.ndarray:
    """``inter / (size_a + size_b - inter)`` clipped to [0, 1]; 0 where the union is empty."""
    union = size_a + size_b - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    return np.clip(iou, 0.0, 1.0)


def pair_iou(a: np.ndarray, b: np.ndarray, mode: str) -> np.ndarray:
    """IoU of paired boxes (K, 7), (K, 7) -> (K,); ``mode`` ``"bev"`` or ``"3d"``.

    No validation and no circle screening (exact for any pair): for callers that already validated
    their boxes with :func:`validate_boxes` and screened pairs with :func:`may_overlap` (NMS).
    """
    inter = _overlap_area_pairs(a, b)
    size_a, size_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    if mode == "3d":
        inter = inter * height_overlap(a, b)
        size_a, size_b = size_a * a[:, 5], size_b * b[:, 5]
    return _ratio(inter, size_a, size_b)


# --------------------------------------------------------------------------- matrices


def _screened_pairs(a: np.ndarray, b: np.ndarray, use_z: bool) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(ia, ib)`` of the pairs of (N, 7) x (M, 7) that pass :func:`may_overlap`.

    Candidates come from a window on x (``|x_a - x_b| <= r_a + max r_b``) over ``b`` sorted by x,
    so the cost follows the number of nearby pairs rather than N x M.
    """
    none = np.zeros(0, dtype=np.int64)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return none, none
    by_x = np.argsort(b[:, 0], kind="stable")
    xb = b[by_x, 0]
    reach = 0.5 * np.hypot(a[:, 3], a[:, 4]) + 0.5 * np.hypot(b[:, 3], b[:, 4]).max()
    lo = np.searchsorted(xb, a[:, 0] - reach, side="left")
    hi = np.searchsorted(xb, a[:, 0] + reach, side="right")
    ra, rb = 0.5 * np.hypot(a[:, 3], a[:, 4]), 0.5 * np.hypot(b[:, 3], b[:, 4])
    ia, ib = [none], [none]
    for rows, cols in range_pairs(lo, hi):
        cols = by_x[cols]
        near = circles_meet(a[:, 0], a[:, 1], ra, rows, b[:, 0], b[:, 1], rb, cols)
        rows, cols = rows[near], cols[near]
        ok = may_overlap(a[rows], b[cols], use_z)
        ia.append(rows[ok])
        ib.append(cols[ok])
    return np.concatenate(ia), np.concatenate(ib)


def bev_overlap_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact BEV intersection areas of rotated footprints. ``a`` (N, 7), ``b`` (M, 7) -> (N, M) m²."""
    a, b = validate_boxes(a, "a"), validate_boxes(b, "b")
    out = np.zeros((a.shape[0], b.shape[0]))
    ia, ib = _screened_pairs(a, b, use_z=False)
    out[ia, ib] = _overlap_area_pairs(a[ia], b[ib])
    return out


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotated BEV IoU. ``a`` (N, 7), ``b`` (M, 7) -> (N, M) in [0, 1] (0 for zero-area boxes)."""
    a, b = validate_boxes(a, "a"), validate_boxes(b, "b")
    out = np.zeros((a.shape[0], b.shape[0]))
    ia, ib = _screened_pairs(a, b, use_z=False)
    out[ia, ib] = pair_iou(a[ia], b[ib], "bev")
    return out


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3D IoU of rotated boxes (yaw about z only). ``a`` (N, 7), ``b`` (M, 7) -> (N, M) in [0, 1].

    ``V_inter = bev_overlap_area * height_overlap``; ``IoU = V_inter / (V_a + V_b - V_inter)``;
    0 for zero-volume boxes.
    """
    a, b = validate_boxes(a, "a"), validate_boxes(b, "b")
    out = np.zeros((a.shape[0], b.shape[0]))
    ia, ib = _screened_pairs(a, b, use_z=True)
    out[ia, ib] = pair_iou(a[ia], b[ib], "3d")
    return out


def _paired(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = validate_boxes(a, "a"), validate_boxes(b, "b")
    if a.shape[0] != b.shape[0]:
        raise DataError(f"paired boxes need equal counts, got {a.shape[0]} and {b.shape[0]}", where="a, b",
                        fix="pass two (N, 7) arrays of the same N, or use the (N, M) matrix function")
    return a, b


def _paired_overlap(a: np.ndarray, b: np.ndarray, mode: str) -> np.ndarray:
    out = np.zeros(a.shape[0])
    k = np.flatnonzero(may_overlap(a, b, use_z=mode == "3d"))
    if mode == "area":
        out[k] = _overlap_area_pairs(a[k], b[k])
    else:
        out[k] = pair_iou(a[k], b[k], mode)
    return out


def bev_overlap_area_paired(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """BEV intersection area of ``a[k]`` with ``b[k]``. (N, 7), (N, 7) -> (N,) m²."""
    return _paired_overlap(*_paired(a, b), "area")


def bev_iou_paired(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotated BEV IoU of ``a[k]`` with ``b[k]``. (N, 7), (N, 7) -> (N,) in [0, 1]."""
    return _paired_overlap(*_paired(a, b), "bev")


def iou_3d_paired(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3D IoU of ``a[k]`` with ``b[k]`` (the "aligned" IoU). (N, 7), (N, 7) -> (N,) in [0, 1]."""
    return _paired_overlap(*_paired(a, b), "3d")


# --------------------------------------------------------------------------- image boxes


def rect_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of validated (…, 4) image boxes; broadcasts over leading axes."""
    iw = np.maximum(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0.0)
    ih = np.maximum(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0.0)
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return _ratio(iw * ih, area_a, area_b)


def iou_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of axis-aligned image boxes ``(x1, y1, x2, y2)`` pixels. (N, 4), (M, 4) -> (N, M) in [0, 1].

    Zero-area boxes give 0.
    """
    a, b = validate_rects(a, "a"), validate_rects(b, "b")
    return rect_iou(a[:, None, :], b[None, :, :])


def iou_2d_paired(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of image box ``a[k]`` with ``b[k]``. (N, 4), (N, 4) -> (N,) in [0, 1]."""
    a, b = validate_rects(a, "a"), validate_rects(b, "b")
    if a.shape[0] != b.shape[0]:
        raise DataError(f"paired image boxes need equal counts, got {a.shape[0]} and {b.shape[0]}", where="a, b",
                        fix="pass two (N, 4) arrays of the same N, or use iou_2d for the (N, M) matrix")
    return rect_iou(a, b)
