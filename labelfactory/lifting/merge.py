"""Cross-camera merging: one object seen by two cameras yields one proposal.

Neighbouring nuScenes cameras overlap by ~10 degrees, so an object near a seam is detected in
both images (often truncated in each). Proposals of the same class from *different* cameras whose
BEV IoU exceeds a threshold, or whose centres are close (small objects: a 20 cm offset already
drops the BEV IoU of two pedestrian boxes below any threshold), are linked; the caller refits
each group jointly (both 2D boxes, the union of the points).

A group holds at most one proposal per camera (a camera sees an object once): links are taken
closest centres first and join two groups only when they share no camera. Plain connected
components would chain a row of objects on a camera seam - barrier 1 of camera A, barrier 1 of
camera B, barrier 2 of camera A, ... - into a single box.
"""

from __future__ import annotations

import numpy as np

from labelfactory.geometry.iou import bev_iou_paired


def merge_groups(
    boxes: np.ndarray,
    classes: np.ndarray,
    cameras: np.ndarray,
    bev_iou_threshold: float,
    distance: float,
) -> list[np.ndarray]:
    """Groups of proposals that are one object seen by several cameras.

    ``boxes`` (N, 7), ``classes`` (N,), ``cameras`` (N,) names. Two proposals may be linked when
    they share the class, come from different cameras and have BEV IoU > ``bev_iou_threshold``
    or BEV centre distance < ``distance`` metres; links are taken in order of centre distance
    and never put two proposals of one camera in a group. Returns the groups (index arrays,
    ascending; singletons included) in order of their smallest member.
    """
    n = boxes.shape[0]
    if n == 0:
        return []
    classes = np.asarray(classes)
    cameras = np.asarray(cameras)
    rows, cols = _candidate_pairs(boxes, classes, cameras, distance)
    centre = np.hypot(boxes[rows, 0] - boxes[cols, 0], boxes[rows, 1] - boxes[cols, 1])
    link = centre < distance
    overlap = ~link
    if overlap.any():
        link[overlap] = bev_iou_paired(boxes[rows[overlap]], boxes[cols[overlap]]) > bev_iou_threshold
    rows, cols, centre = rows[link], cols[link], centre[link]
    _, camera_id = np.unique(cameras, return_inverse=True)
    parent = np.arange(n)
    seen = [{int(c)} for c in camera_id]  # cameras of each group, at its root

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for k in np.argsort(centre, kind="stable"):
        a, b = root(int(rows[k])), root(int(cols[k]))
        if a != b and not (seen[a] & seen[b]):
            parent[b] = a
            seen[a] |= seen[b]
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(root(i), []).append(i)
    return sorted((np.asarray(g, dtype=np.int64) for g in groups.values()), key=lambda g: int(g[0]))


#: rows of the pair matrix built at once (bounds its memory to BLOCK x N).
BLOCK = 256


def _candidate_pairs(boxes: np.ndarray, classes: np.ndarray, cameras: np.ndarray,
                     distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``i < j`` (row-major order) of one class, different cameras, whose BEV footprints
    may touch or whose centres may be closer than ``distance``: centre distance within
    ``max(distance, r_i + r_j)`` (``r``: half the BEV diagonal, with a small slack), so every
    pair a link can join is kept. Built ``BLOCK`` rows at a time."""
    n = boxes.shape[0]
    _, cls = np.unique(classes.astype(str), return_inverse=True)
    _, cam = np.unique(cameras.astype(str), return_inverse=True)
    xy = boxes[:, :2]
    radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    rows, cols = [], []
    for start in range(0, n, BLOCK):
        stop = min(start + BLOCK, n)
        block = np.arange(start, stop)
        ok = (cls[block, None] == cls[None, :]) & (cam[block, None] != cam[None, :])
        ok &= np.arange(n)[None, :] > block[:, None]
        gap = np.hypot(xy[block, None, 0] - xy[None, :, 0], xy[block, None, 1] - xy[None, :, 1])
        ok &= gap <= np.maximum(distance, radius[block, None] + radius[None, :]) * (1.0 + 1e-9) + 1e-9
        r, c = np.nonzero(ok)
        rows.append(block[r])
        cols.append(c)
    return np.concatenate(rows), np.concatenate(cols)
