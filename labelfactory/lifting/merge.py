"""Cross-camera merging: one object seen by two cameras yields one proposal.

Neighbouring nuScenes cameras overlap by ~10 degrees, so an object near a seam is detected in
both images (often truncated in each). Proposals of the same class from *different* cameras whose
BEV IoU exceeds a threshold, or whose centres are close (small objects: a 20 cm offset already
drops the BEV IoU of two pedestrian boxes below any threshold), are grouped by connected
components; the caller refits each group jointly (both 2D boxes, the union of the points).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from labelfactory.geometry.iou import bev_iou


def merge_groups(
    boxes: np.ndarray,
    classes: np.ndarray,
    cameras: np.ndarray,
    bev_iou_threshold: float,
    distance: float,
) -> list[np.ndarray]:
    """Groups of proposals that are one object seen by several cameras.

    ``boxes`` (N, 7), ``classes`` (N,), ``cameras`` (N,) names. Two proposals are linked when
    they share the class, come from different cameras and have BEV IoU > ``bev_iou_threshold``
    or BEV centre distance < ``distance`` metres. Returns the connected components (index arrays,
    ascending; singletons included) in order of their smallest member.
    """
    n = boxes.shape[0]
    if n == 0:
        return []
    classes = np.asarray(classes)
    cameras = np.asarray(cameras)
    candidate = np.triu((classes[:, None] == classes[None, :]) & (cameras[:, None] != cameras[None, :]), k=1)
    link = np.zeros_like(candidate)
    if candidate.any():
        centre = np.hypot(boxes[:, None, 0] - boxes[None, :, 0], boxes[:, None, 1] - boxes[None, :, 1])
        link = candidate & ((centre < distance) | (bev_iou(boxes, boxes) > bev_iou_threshold))
    rows, cols = np.nonzero(link)
    graph = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    groups: dict[int, list[int]] = {}
    for i, lab in enumerate(labels):
        groups.setdefault(int(lab), []).append(i)
    return sorted((np.asarray(g, dtype=np.int64) for g in groups.values()), key=lambda g: int(g[0]))
