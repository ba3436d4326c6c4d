"""Hypothesis strategies and brute-force references shared by the geometry tests."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import strategies as st
from shapely.geometry import Polygon

# Small scenes so that random pairs overlap often; sizes may be exactly zero (degenerate boxes).
coord = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
size = st.one_of(st.just(0.0), st.floats(0.05, 6.0))
positive_size = st.floats(0.05, 6.0)
yaw = st.floats(-math.pi, math.pi)


@st.composite
def box(draw, sizes=size, xy=coord) -> np.ndarray:
    """One box (7,): centre in a 6 m square, z in [-1, 1], sizes in [0, 6] m (sometimes 0)."""
    return np.array([draw(xy), draw(xy), draw(st.floats(-1.0, 1.0)), draw(sizes), draw(sizes), draw(sizes), draw(yaw)])


def boxes(min_size: int = 0, max_size: int = 8, sizes=size, xy=coord):
    """(N, 7) arrays of boxes."""
    return st.lists(box(sizes, xy), min_size=min_size, max_size=max_size).map(
        lambda rows: np.array(rows, dtype=np.float64).reshape(-1, 7)
    )


def rotation_loop_corners(b: np.ndarray) -> np.ndarray:
    """Brute-force corners of one box (7,) in the documented order, (8, 3), by explicit loops."""
    x, y, z, l, w, h, a = b
    signs = [(1, -1, -1), (1, 1, -1), (-1, 1, -1), (-1, -1, -1), (1, -1, 1), (1, 1, 1), (-1, 1, 1), (-1, -1, 1)]
    out = []
    for sl, sw, sh in signs:
        lx, ly, lz = sl * l / 2, sw * w / 2, sh * h / 2
        out.append([x + math.cos(a) * lx - math.sin(a) * ly, y + math.sin(a) * lx + math.cos(a) * ly, z + lz])
    return np.array(out)


def footprint(b: np.ndarray) -> Polygon:
    """Shapely polygon of a box's BEV footprint from the brute-force corners."""
    return Polygon(rotation_loop_corners(b)[:4, :2])


def shapely_area(a: np.ndarray, b: np.ndarray) -> float:
    if a[3] * a[4] == 0 or b[3] * b[4] == 0:
        return 0.0
    return footprint(a).intersection(footprint(b)).area


def height_overlap(a: np.ndarray, b: np.ndarray) -> float:
    return max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))


def shapely_bev_iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = shapely_area(a, b)
    union = a[3] * a[4] + b[3] * b[4] - inter
    return inter / union if union > 0 else 0.0


def shapely_iou_3d(a: np.ndarray, b: np.ndarray) -> float:
    inter = shapely_area(a, b) * height_overlap(a, b)
    union = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter
    return inter / union if union > 0 else 0.0


def greedy_reference(iou: np.ndarray, scores, thr: float, labels=None) -> list[int]:
    """Textbook greedy NMS in pure Python on a full IoU matrix (iou[k][i]: kept k vs later i)."""
    n = len(scores)
    order = sorted(range(n), key=lambda i: (-scores[i], i))
    keep: list[int] = []
    for i in order:
        same = [k for k in keep if labels is None or labels[k] == labels[i]]
        if all(not iou[k][i] > thr for k in same):
            keep.append(i)
    return keep
