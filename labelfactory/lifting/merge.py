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
    candidate = np.triu((classes[:, None] == classes[None, :]) & (cameras[:, None] != cameras[None, :]), k=1)
    rows, cols = np.nonzero(candidate)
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
