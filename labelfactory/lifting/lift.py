"""``lift_frame``: every 2D detection of a frame to a 3D proposal (the ``gbs`` stage's math).

Input: the frame's LiDAR points, its cameras and its ``detect2d`` rows; output: a
``schemas.PROPOSALS`` table, one row per proposal. What happens to a detection:

* score below ``score_threshold``: not lifted (both presets);
* class without a size prior: :class:`~labelfactory.errors.ConfigError` naming the key;
* camera not in the frame, NaN or inverted box: :class:`~labelfactory.errors.DataError`;
* box with no area inside its image: not lifted (nothing to lift);
* ``fnp``: dropped when no LiDAR point projects into its box or no candidate passes the range /
  IoU gates (as FnP does); ``default``: always lifted, with ``score x empty_score_scale`` when no
  support return ends up inside the box (``keep_empty=False`` drops those).

Memory: the box search of both presets (and the default's joint refit of merged groups) runs
over at most :data:`CHUNK_DETECTIONS` objects at a time, so the search's peak memory per frame
does not grow with the number of detections. Each object's search is independent of the others
in its batch, so the chunked result equals the one-batch result bit for bit (``tests/badinput``).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from labelfactory.data.frame import Camera
from labelfactory.errors import DataError, SchemaError
from labelfactory.geometry.boxes import normalize_yaw
from labelfactory.geometry.nms import batched_nms_2d
from labelfactory.lifting import gbs_default, gbs_fnp
from labelfactory.lifting.config import GBSConfig
from labelfactory.lifting.evidence import Evidence, gather_camera
from labelfactory.lifting.frustum import camera_view, point_columns
from labelfactory.lifting.ground import GroundModel, estimate_ground
from labelfactory.lifting.merge import merge_groups
from labelfactory.schemas import PROPOSALS

REQUIRED_COLUMNS = ("det_id", "frame_id", "camera", "x1", "y1", "x2", "y2", "class_name", "score")
#: objects searched in one batch by the default preset (bounds the search's peak memory).
CHUNK_DETECTIONS = 256


def in_chunks(fit, items: list, *args) -> list:
    """``fit(items, *args)`` (one result per item) over consecutive slices of at most
    :data:`CHUNK_DETECTIONS` items."""
    out: list = []
    size = CHUNK_DETECTIONS
    for start in range(0, len(items), size):
        out.extend(fit(items[start:start + size], *args))
    return out


class DetectionRows:
    """The detections of one frame as arrays (validated, thresholded, clipped to their image)."""

    def __init__(self, dets: pa.Table, cameras: tuple[Camera, ...], score_threshold: float,
                 nms_2d_iou: float = 1.0):
        missing = [c for c in REQUIRED_COLUMNS if c not in dets.column_names]
        if missing:
            raise SchemaError(f"detections table lacks columns {missing}", where="detect2d rows",
                              fix="pass detect2d output (schemas.DETECTIONS_2D)")
        col = {c: dets.column(c).to_pylist() for c in REQUIRED_COLUMNS}
        rects = np.array([col["x1"], col["y1"], col["x2"], col["y2"]], dtype=np.float64).T.reshape(-1, 4)
        scores = np.asarray(col["score"], dtype=np.float64)
        frame = col["frame_id"][0] if col["frame_id"] else ""
        where = f"frame {frame} detections"
        bad = ~np.all(np.isfinite(rects), axis=1) | ~np.isfinite(scores)
        if bad.any():
            first = col["det_id"][int(np.argmax(bad))]
            raise DataError(f"{int(bad.sum())} detection(s) have NaN/inf boxes or scores (first {first})",
                            where=where, fix="repair or drop those detections in detect2d")
        inverted = (rects[:, 2] < rects[:, 0]) | (rects[:, 3] < rects[:, 1])
        if inverted.any():
            first = col["det_id"][int(np.argmax(inverted))]
            raise DataError(f"{int(inverted.sum())} detection(s) have x2 < x1 or y2 < y1 (first {first})",
                            where=where, fix="boxes are (x1, y1, x2, y2) pixels; convert from (x, y, w, h)")
        by_name = {c.name: c for c in cameras}
        unknown = sorted({c for c in col["camera"] if c not in by_name})
        if unknown:
            raise DataError(f"detections on cameras {unknown} the frame does not have ({sorted(by_name)})",
                            where=where, fix="run detect2d and gbs on the same ingest")
        size = np.array([[by_name[c].width, by_name[c].height] for c in col["camera"]], dtype=np.float64).reshape(-1, 2)
        clipped = rects.copy()
        clipped[:, [0, 2]] = np.clip(rects[:, [0, 2]], 0.0, size[:, :1])
        clipped[:, [1, 3]] = np.clip(rects[:, [1, 3]], 0.0, size[:, 1:])
        # Scores are stored as float32: compare in float32 so 0.45 passes a 0.45 threshold.
        passes = scores.astype(np.float32) >= np.float32(score_threshold)
        keep = passes & (clipped[:, 2] > clipped[:, 0]) & (clipped[:, 3] > clipped[:, 1])
        index = np.flatnonzero(keep)
        if nms_2d_iou < 1.0 and index.size:
            groups = np.array([f"{col['camera'][i]}\0{col['class_name'][i]}" for i in index])
            index = np.sort(index[batched_nms_2d(clipped[index], scores[index], groups, nms_2d_iou)])
        self.frame_id = frame
        self.det_id = np.asarray(col["det_id"], dtype=object)[index]
        self.camera = np.asarray(col["camera"], dtype=object)[index]
        self.class_name = np.asarray(col["class_name"], dtype=object)[index]
        self.rect = clipped[index]
        self.score = scores[index]
        self.cameras = cameras

    def __len__(self) -> int:
        return self.det_id.size

    def by_camera(self) -> list[tuple[Camera, np.ndarray]]:
        """(camera, row indices) for every camera with detections, in the frame's camera order."""
        out = [(cam, np.flatnonzero(self.camera == cam.name)) for cam in self.cameras]
        return [(cam, idx) for cam, idx in out if idx.size]


def ego_forward_yaw(lidar2ego: np.ndarray | None) -> float:
    """Yaw (lidar frame) of the ego's forward axis (+x of the ego frame); 0 without a pose."""
    if lidar2ego is None:
        return 0.0
    fwd = np.asarray(lidar2ego, dtype=np.float64)[:3, :3].T @ np.array([1.0, 0.0, 0.0])
    return float(np.arctan2(fwd[1], fwd[0]))


def lift_frame(
    points: np.ndarray,
    cameras: tuple[Camera, ...],
    dets: pa.Table,
    cfg: GBSConfig,
    *,
    lidar2ego: np.ndarray | None = None,
    ground: GroundModel | None = None,
) -> pa.Table:
    """3D proposals of one frame. ``points`` (P, >=3) lidar frame; ``dets``: detect2d rows of this
    frame; ``lidar2ego`` (4, 4) gives the heading cue of the default preset (ego forward);
    ``ground``: a precomputed ground model (default: estimated from ``points``).

    Returns a ``schemas.PROPOSALS`` table (empty, well-formed, when nothing is lifted).
    """
    raw = np.asarray(points)
    if raw.ndim != 2 or raw.shape[1] < 3:
        raise DataError(f"points must have shape (P, >=3), got {raw.shape}", where="lift_frame",
                        fix="pass the sweep as an (P, C) array with x, y, z first")
    pts = np.ascontiguousarray(raw[:, :3], dtype=np.float64)
    rows = DetectionRows(dets, cameras, cfg.score_threshold, cfg.nms_2d_iou)
    if len(rows) == 0:
        return PROPOSALS.empty_table()
    for name in set(rows.class_name):
        cfg.prior(name)  # fail early, naming the missing key
    if cfg.preset == "fnp":
        out = _lift_fnp(pts, rows, cfg)
    else:
        out = _lift_default(pts, rows, cfg, ground if ground is not None else estimate_ground(pts, cfg.ground),
                            ego_forward_yaw(lidar2ego))
    return proposals_table(out, pts, rows.frame_id, "gbs:" + cfg.preset)


def _lift_fnp(points: np.ndarray, rows: DetectionRows, cfg: GBSConfig) -> list[dict]:
    out = []
    columns = point_columns(points)
    for cam, idx in rows.by_camera():
        view = camera_view(points, cam, columns=columns)
        priors = np.array([cfg.prior(c) for c in rows.class_name[idx]], dtype=np.float64)
        results = in_chunks(lambda ks, v, p: gbs_fnp.lift_camera(v, rows.rect[idx[ks]], priors[ks], p),
                            np.arange(idx.size), view, cfg.fnp)
        norm = cfg.fnp.density_weight + cfg.fnp.iou_weight
        for i, res in zip(idx, results):
            if res is None:
                continue
            box = res.box.copy()
            box[6] = normalize_yaw(box[6])
            out.append(_row(rows, i, box, float(rows.score[i]), float(np.clip(res.score / norm, 0.0, 1.0))))
    return out


def _lift_default(points: np.ndarray, rows: DetectionRows, cfg: GBSConfig, ground: GroundModel,
                  forward: float) -> list[dict]:
    sp = cfg.search
    evidences: list[Evidence] = []
    order: list[np.ndarray] = []
    columns = point_columns(points)
    for cam, idx in rows.by_camera():
        view = camera_view(points, cam, min_depth=sp.min_depth, columns=columns)
        priors = np.array([cfg.prior(c) for c in rows.class_name[idx]], dtype=np.float64)
        evidences.extend(gather_camera(view, rows.rect[idx], priors, ground.height_above(view.xyz), sp))
        order.append(idx)
    rows_of = np.concatenate(order).astype(np.int64)  # result k belongs to detection rows_of[k]
    results = in_chunks(gbs_default.fit_objects, evidences, ground, sp)
    groups, fitted = _merge_across_cameras(rows, rows_of, results, evidences, ground, cfg)
    out = []
    for g, res in zip(groups, fitted):
        members = rows_of[g]
        lead = int(members[np.argmax(rows.score[members])])
        empty = res.n_in == 0
        if empty and not cfg.keep_empty:
            continue
        score = float(rows.score[lead]) * (1.0 - cfg.geo_weight + cfg.geo_weight * res.score_geo)
        if empty:
            score *= cfg.empty_score_scale
        box = res.box.copy()
        box[6] = gbs_default.heading_from_ego(box[6], forward)
        out.append(_row(rows, lead, box, score, res.score_geo))
    out.sort(key=lambda r: r["order"])
    return out


def _merge_across_cameras(rows: DetectionRows, rows_of: np.ndarray, results: list, evidences: list,
                          ground: GroundModel, cfg: GBSConfig) -> tuple[list[np.ndarray], list]:
    """Groups of results that are one object seen by several cameras, and one result per group
    (a joint refit for groups of two or more; ``merge_cameras=False``: every result alone)."""
    if not cfg.merge_cameras or len(results) < 2:
        return [np.array([k]) for k in range(len(results))], list(results)
    boxes = np.stack([r.box for r in results])
    groups = merge_groups(boxes, rows.class_name[rows_of], rows.camera[rows_of], cfg.merge_bev_iou, cfg.merge_distance)
    multi = [g for g in groups if g.size > 1]

    def fit_groups(chunk: list[np.ndarray], ground: GroundModel, params) -> list:
        return gbs_default.fit_joint([[evidences[k] for k in g] for g in chunk], [boxes[g] for g in chunk], ground, params)

    joint = in_chunks(fit_groups, multi, ground, cfg.search)
    joint_of = {int(g[0]): res for g, res in zip(multi, joint)}
    return groups, [results[g[0]] if g.size == 1 else joint_of[int(g[0])] for g in groups]


def _row(rows: DetectionRows, i: int, box: np.ndarray, score: float, score_geo: float) -> dict:
    return {
        "order": i,
        "det_id": str(rows.det_id[i]),
        "camera": str(rows.camera[i]),
        "class_name": str(rows.class_name[i]),
        "box": box,
        "score": float(np.clip(score, 0.0, 1.0)),
        "score_2d": float(rows.score[i]),
        "score_geo": float(score_geo),
    }


def count_points_in_boxes_grid(points: np.ndarray, boxes: np.ndarray, cell: float = 2.0) -> np.ndarray:
    """:func:`labelfactory.geometry.boxes.count_points_in_boxes` (margin 0, closed faces), for all
    boxes in one vectorised pass: the points are bucketed once into ``cell``-metre BEV cells
    (one sort); every box tests only the points of the cells its circumscribed square touches
    (one contiguous run of the sorted points per cell row). Returns (N,) int64."""
    counts = np.zeros(boxes.shape[0], dtype=np.int64)
    if boxes.shape[0] == 0 or points.shape[0] == 0:
        return counts
    pts = np.asarray(points, dtype=np.float64)
    origin = pts[:, :2].min(axis=0)
    ij = np.floor((pts[:, :2] - origin) / cell).astype(np.int64)
    n_col = int(ij[:, 0].max()) + 1
    n_row = int(ij[:, 1].max()) + 1
    key = ij[:, 1] * n_col + ij[:, 0]
    order = np.argsort(key)
    sorted_key = key[order]
    radius = np.hypot(boxes[:, 3] / 2.0, boxes[:, 4] / 2.0)
    c0 = np.clip(np.floor((boxes[:, 0] - radius - origin[0]) / cell), 0, n_col - 1).astype(np.int64)
    c1 = np.clip(np.floor((boxes[:, 0] + radius - origin[0]) / cell), 0, n_col - 1).astype(np.int64)
    r0 = np.floor((boxes[:, 1] - radius - origin[1]) / cell).astype(np.int64)
    r1 = np.floor((boxes[:, 1] + radius - origin[1]) / cell).astype(np.int64)
    r0, r1 = np.clip(r0, 0, n_row - 1), np.clip(r1, 0, n_row - 1)
    # One (box, cell row) run per row of the box's square.
    n_rows = np.maximum(r1 - r0 + 1, 0)
    run_box = np.repeat(np.arange(boxes.shape[0]), n_rows)
    run_row = r0[run_box] + np.arange(run_box.size) - np.repeat(np.cumsum(n_rows) - n_rows, n_rows)
    lo = np.searchsorted(sorted_key, run_row * n_col + c0[run_box], side="left")
    hi = np.searchsorted(sorted_key, run_row * n_col + c1[run_box], side="right")
    n = hi - lo
    box = np.repeat(run_box, n)
    cand = pts[order[np.arange(box.size) - np.repeat(np.cumsum(n) - n - lo, n)]]
    b = boxes[box]
    # The expressions of geometry.boxes.points_to_box_local, so the membership is bit-identical.
    d = cand[:, :3] - b[:, :3]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    lx = d[:, 0] * c + d[:, 1] * s
    ly = -d[:, 0] * s + d[:, 1] * c
    inside = ((np.abs(lx) <= b[:, 3] / 2.0 + 0.0) & (np.abs(ly) <= b[:, 4] / 2.0 + 0.0)
              & (np.abs(d[:, 2]) <= b[:, 5] / 2.0 + 0.0))
    return np.bincount(box[inside], minlength=boxes.shape[0]).astype(np.int64)


def proposals_table(rows: list[dict], points: np.ndarray, frame_id: str, method: str, id_tag: str = "gbs") -> pa.Table:
    """Build a ``schemas.PROPOSALS`` table from proposal dicts (``det_id, camera, class_name,
    box (7,), score, score_2d, score_geo``); ``num_points`` counts the frame's points inside."""
    if not rows:
        return PROPOSALS.empty_table()
    boxes = np.stack([r["box"] for r in rows]).astype(np.float64)
    counts = count_points_in_boxes_grid(points[:, :3], boxes)
    ids = [f"{r['det_id']}:{id_tag}" + ("" if r.get("suffix") is None else f":{r['suffix']}") for r in rows]
    data = {
        "proposal_id": ids,
        "frame_id": [frame_id] * len(rows),
        "det_id": [r["det_id"] for r in rows],
        "camera": [r["camera"] for r in rows],
        "class_name": [r["class_name"] for r in rows],
        **{c: boxes[:, k].astype(np.float32) for k, c in enumerate(("x", "y", "z", "l", "w", "h", "yaw"))},
        "score": np.array([r["score"] for r in rows], dtype=np.float32),
        "score_2d": np.array([r["score_2d"] for r in rows], dtype=np.float32),
        "score_geo": np.array([r["score_geo"] for r in rows], dtype=np.float32),
        "num_points": counts.astype(np.int32),
        "method": [method] * len(rows),
    }
    return pa.Table.from_pydict(data, schema=PROPOSALS)
