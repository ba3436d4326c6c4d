"""Class-agnostic object discovery in 2D-box frustums (OP3Det-style; our reconstruction).

OP3Det's code is not public (``docs/gbs.md``, "Discovery"); this follows its published idea - lift
2D evidence with LiDAR at several 3D proximity scales, fit boxes without class priors, rank by
objectness, merge across scales - with no learned part:

1. per 2D detection: the non-ground returns whose pixel is in the box (ground:
   :mod:`labelfactory.lifting.ground`);
2. for every proximity threshold ``tau`` (default 0.2, 0.5, 1, 2 m): clusters = connected
   components of the ``tau``-neighbourhood graph (scipy KD-tree) or open3d DBSCAN
   (``eps = tau``), each with at least ``min_points`` returns;
3. each cluster -> a yaw-aligned box: the minimum-area rectangle of its BEV points
   (``cv2.minAreaRect``; ``l`` the longer side, yaw along it), z from the ground under it (when
   the cluster starts within ``ground_snap`` of the ground) or its lowest return to its highest;
4. objectness = ``fit_weight * IoU(projected box, 2D box) + (1 - fit_weight) * fill``, ``fill``
   the share of the detection's non-ground returns the cluster holds; ``score = score_2d *
   objectness``;
5. the best ``max_per_detection`` boxes of each detection, then class-agnostic 3D NMS over the
   frame (all scales and detections).

Boxes carry the prompting detection's class name, but no class knowledge shaped them.
"""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow as pa
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from labelfactory.data.frame import Camera
from labelfactory.errors import DataError
from labelfactory.geometry.iou import iou_2d
from labelfactory.geometry.nms import nms_bev
from labelfactory.lifting.config import DiscoveryConfig
from labelfactory.lifting.frustum import camera_view, point_columns
from labelfactory.lifting.ground import GroundModel, estimate_ground
from labelfactory.lifting.lift import DetectionRows, proposals_table
from labelfactory.lifting.scoring import projected_rects

#: a cluster whose lowest return is within this of the ground rests on it (metres).
GROUND_SNAP = 0.5
#: smallest box extent (metres) - single-line clusters still get a volume.
MIN_EXTENT = 0.1


def cluster_labels(points: np.ndarray, tau: float, min_points: int, method: str = "components") -> np.ndarray:
    """Cluster ids (n,) of ``points`` (n, 3) at proximity ``tau`` metres; -1 = noise / too small.

    ``components``: connected components of the graph linking points closer than ``tau``;
    ``dbscan``: open3d DBSCAN with ``eps = tau`` and ``min_points``.
    """
    n = points.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if method == "dbscan":
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        labels = np.asarray(pcd.cluster_dbscan(eps=float(tau), min_points=int(min_points)), dtype=np.int64)
    else:
        pairs = cKDTree(points).query_pairs(tau, output_type="ndarray")
        graph = coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        labels = labels.astype(np.int64)
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    small = ids[counts < min_points]
    labels[np.isin(labels, small)] = -1
    return labels


def fit_cluster_box(points: np.ndarray, ground: GroundModel) -> np.ndarray:
    """Yaw-aligned box (7,) of a cluster (n >= 1, 3): BEV minimum-area rectangle + z extent."""
    (cx, cy), (a, b), angle = cv2.minAreaRect(points[:, :2].astype(np.float32))
    yaw = np.deg2rad(angle)
    length, width = float(a), float(b)
    if width > length:
        length, width, yaw = width, length, yaw + np.pi / 2.0
    z_top = float(points[:, 2].max())
    z_low = float(points[:, 2].min())
    g = float(ground.height_at(np.array([cx, cy])))
    z_bottom = g if z_low - g < GROUND_SNAP else z_low
    height = max(z_top - z_bottom, MIN_EXTENT)
    yaw = (yaw + np.pi) % (2.0 * np.pi) - np.pi
    return np.array([cx, cy, z_bottom + height / 2.0, max(length, MIN_EXTENT), max(width, MIN_EXTENT), height, yaw])


def discover_detection(
    xyz: np.ndarray, rect: np.ndarray, camera: Camera, ground: GroundModel, cfg: DiscoveryConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate boxes of one detection from its non-ground frustum returns ``xyz`` (n, 3).

    Returns ``boxes`` (K, 7), ``objectness`` (K,) and ``scale`` (K,) (the tau of each box), the
    best ``max_per_detection`` first.
    """
    boxes, fills, taus = [], [], []
    n = xyz.shape[0]
    for tau in cfg.taus:
        labels = cluster_labels(xyz, tau, cfg.min_points, cfg.method)
        for lab in np.unique(labels[labels >= 0]):
            member = xyz[labels == lab]
            box = fit_cluster_box(member, ground)
            if np.hypot(box[3], box[4]) > cfg.max_extent:
                continue
            boxes.append(box)
            fills.append(member.shape[0] / n)
            taus.append(tau)
    if not boxes:
        return np.zeros((0, 7)), np.zeros(0), np.zeros(0)
    boxes_a = np.stack(boxes)
    rects, valid = projected_rects(boxes_a, camera)
    iou = np.where(valid, iou_2d(rects, rect[None])[:, 0], 0.0)
    objectness = cfg.fit_weight * iou + (1.0 - cfg.fit_weight) * np.asarray(fills)
    keep = iou > cfg.min_projected_iou
    order = np.flatnonzero(keep)[np.argsort(-objectness[keep], kind="stable")][: cfg.max_per_detection]
    return boxes_a[order], objectness[order], np.asarray(taus)[order]


def discover_frame(
    points: np.ndarray,
    cameras: tuple[Camera, ...],
    dets: pa.Table,
    cfg: DiscoveryConfig,
    *,
    ground: GroundModel | None = None,
) -> pa.Table:
    """Class-agnostic proposals of one frame (``schemas.PROPOSALS``, ``method="discovery"``).

    ``points`` (P, >=3) lidar frame; ``dets``: detect2d rows of the frame; ``ground``: a
    precomputed ground model (default: estimated from ``points``).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f"points must have shape (P, >=3), got {pts.shape}", where="discover_frame",
                        fix="pass the sweep as an (P, C) array with x, y, z first")
    rows = DetectionRows(dets, cameras, cfg.score_threshold)
    if len(rows) == 0:
        return proposals_table([], pts, rows.frame_id, "discovery")
    ground = ground if ground is not None else estimate_ground(pts, cfg.ground)
    out: list[dict] = []
    columns = point_columns(pts)
    for cam, idx in rows.by_camera():
        view = camera_view(pts, cam, min_depth=cfg.min_depth, columns=columns)
        non_ground = ground.height_above(view.xyz) >= ground.tolerance
        for i in idx:
            mask = view.in_rect(rows.rect[i]) & non_ground
            boxes, objectness, _ = discover_detection(view.xyz[mask], rows.rect[i], cam, ground, cfg)
            for k, (box, obj) in enumerate(zip(boxes, objectness)):
                out.append({
                    "det_id": str(rows.det_id[i]), "camera": cam.name, "class_name": str(rows.class_name[i]),
                    "box": box, "score": float(np.clip(rows.score[i] * obj, 0.0, 1.0)),
                    "score_2d": float(rows.score[i]), "score_geo": float(obj), "suffix": str(k),
                })
    if out:
        boxes = np.stack([r["box"] for r in out])
        keep = nms_bev(boxes, np.array([r["score"] for r in out]), cfg.nms_iou, mode="3d")
        out = [out[k] for k in np.sort(keep)]
    return proposals_table(out, pts, rows.frame_id, "discovery", id_tag="disc")
