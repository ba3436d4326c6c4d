"""Per-camera PNGs with 3D boxes projected as wireframes.

Each box edge is transformed into the camera frame, clipped at the near plane
``z = MIN_DEPTH`` (so boxes that straddle the camera draw only their visible part instead of
wrapping through infinity), projected with ``K`` and clipped to the image rectangle. Boxes with
no edge left in the image are not drawn. The front face carries a cross so heading errors show.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from labelfactory.data.frame import Camera, Frame
from labelfactory.errors import DataError
from labelfactory.geometry.boxes import BOX_EDGES, as_boxes, box_corners, transform_points
from labelfactory.geometry.projection import MIN_DEPTH
from labelfactory.imageio import read_image
from labelfactory.viz.colors import GT_SOURCE, source_bgr
from labelfactory.viz.draw import (
    HEADER_LINE_PX,
    LabelPlacer,
    box_layer,
    clip_segments_to_rect,
    header,
    legend_entries,
    source_layers,
    write_png,
)

#: Narrowest camera PNG of ``labelfactory viz`` (pixels of the image part; ``render_frame``'s default).
MIN_WIDTH_PX = 640
#: Rows of the title/legend strip stacked above each camera image.
CAMERA_HEADER_PX = 2 * HEADER_LINE_PX
#: Wireframe segments: the 12 box edges plus the two diagonals of the front face (corners 0, 1, 4, 5).
WIRE_SEGMENTS: tuple[tuple[int, int], ...] = (*BOX_EDGES, (0, 5), (1, 4))
_SEG_A = np.array([a for a, _ in WIRE_SEGMENTS])
_SEG_B = np.array([b for _, b in WIRE_SEGMENTS])


def clip_segments_near(
    a: np.ndarray, b: np.ndarray, min_depth: float = MIN_DEPTH
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip camera-frame 3D segments to ``z >= min_depth`` (vectorised).

    ``a``, ``b``: (..., 3) endpoints in the camera frame (metres). Returns the clipped endpoints
    (..., 3) and ``keep`` (...) bool, False where both endpoints are behind the near plane.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    za, zb = a[..., 2], b[..., 2]
    behind_a, behind_b = za < min_depth, zb < min_depth
    keep = ~(behind_a & behind_b)
    dz = zb - za
    t = np.where(np.abs(dz) > 1e-12, (min_depth - za) / np.where(np.abs(dz) > 1e-12, dz, 1.0), 0.0)
    cut = a + t[..., None] * (b - a)
    return np.where(behind_a[..., None], cut, a), np.where(behind_b[..., None], cut, b), keep


def project_wireframes(
    boxes: np.ndarray, K: np.ndarray, lidar2cam: np.ndarray, width: int, height: int, min_depth: float = MIN_DEPTH
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image-space wireframe segments of 3D boxes.

    ``boxes`` (N, 7) lidar frame; ``K`` (3, 3); ``lidar2cam`` (4, 4). Returns ``uv_a``, ``uv_b``
    (N, S, 2) float pixel endpoints for the :data:`WIRE_SEGMENTS` and ``keep`` (N, S) bool: the
    segment has a part in front of the near plane *and* inside the ``width`` x ``height`` image.
    Endpoints are clipped to both, so they are always finite and inside the image.
    """
    b = as_boxes(boxes)
    n, s = b.shape[0], len(WIRE_SEGMENTS)
    if n == 0:
        return np.zeros((0, s, 2)), np.zeros((0, s, 2)), np.zeros((0, s), dtype=bool)
    cam = transform_points(box_corners(b).reshape(-1, 3), lidar2cam).reshape(n, 8, 3)
    a3, b3, keep = clip_segments_near(cam[:, _SEG_A], cam[:, _SEG_B], min_depth)
    K = np.asarray(K, dtype=np.float64)

    def project(p: np.ndarray) -> np.ndarray:
        uvw = p @ K.T
        z = np.where(keep, uvw[..., 2], 1.0)  # clipped endpoints have z >= min_depth > 0
        return uvw[..., :2] / z[..., None]

    ua, ub = project(a3), project(b3)
    ca, cb, inside = clip_segments_to_rect(ua.reshape(-1, 2), ub.reshape(-1, 2), width - 1, height - 1)
    keep = keep & inside.reshape(n, s)
    return ca.reshape(n, s, 2), cb.reshape(n, s, 2), keep


def render_cameras(
    frame: Frame,
    boxes: np.ndarray | None,
    classes,
    sources,
    out_dir: str | Path,
    gt_boxes: np.ndarray | None = None,
    *,
    gt_classes=None,
    scale: float = 1.0,
    cameras: list[str] | None = None,
    min_width: int = 0,
) -> list[Path]:
    """One PNG per camera of ``frame`` with ``boxes`` (N, 7) projected, and GT when given.

    ``classes`` (N,) names and ``sources`` (N,) source strings colour and name the boxes;
    ``gt_boxes`` (G, 7) are drawn in the GT colour, named by ``gt_classes`` (G,) when given.
    Images are read from ``frame.cameras[i].image_path`` with OpenCV and must have the
    calibrated size. ``scale`` resizes the output (e.g. 0.5 for a quick-scroll folder), but
    never below ``min_width`` pixels of width (nor above the image's own size for that reason);
    ``cameras`` restricts to those names. Names are decluttered (:class:`LabelPlacer`); the
    legend counts the boxes drawn. Files are ``<out_dir>/<frame_id>_<camera>.png``.
    """
    out_dir = Path(out_dir)
    where = f"frame {frame.frame_id}"
    if not 0 < scale <= 4:
        raise DataError(f"scale must be in (0, 4], got {scale}", where=where, fix="pass e.g. scale=0.5")
    gt, gt_names = box_layer(gt_boxes, gt_classes, "gt_boxes", where)
    labels, label_names = box_layer(boxes, classes, "boxes", where)
    layers = [(GT_SOURCE, gt, gt_names)] + source_layers(labels, label_names, sources, where)

    wanted = frame.cameras if cameras is None else [frame.camera(name) for name in cameras]
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", frame.frame_id)
    out = []
    for cam in wanted:
        s = max(scale, min(float(min_width) / cam.width, 4.0)) if cam.width > 0 else scale
        img = _read_image(cam, frame.frame_id, s)
        K = np.diag([s, s, 1.0]) @ cam.K
        h, w = img.shape[:2]
        counts: Counter[str] = Counter()
        names: list[tuple[np.ndarray, str, tuple[int, int, int]]] = []
        for fam, layer_boxes, layer_names in layers:
            if len(layer_boxes) == 0:
                continue
            ua, ub, keep = project_wireframes(layer_boxes, K, cam.lidar2cam, w, h)
            color, thickness = source_bgr(fam), 2
            for k in np.flatnonzero(keep.any(axis=1)):
                counts[fam] += 1
                pa_, pb_ = np.round(ua[k, keep[k]]).astype(int), np.round(ub[k, keep[k]]).astype(int)
                for p, q in zip(pa_, pb_):
                    cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), color, thickness, cv2.LINE_8)
                if layer_names[k]:
                    names.append((np.concatenate([pa_, pb_]), str(layer_names[k]), color))
        placer = LabelPlacer(img, 0.5)
        for pts, name, color in names:
            placer.place(name, (int(pts[:, 0].min()), max(int(pts[:, 1].min()) - 4, 12)), color)
        legend = legend_entries({fam: counts[fam] for fam, _, _ in layers})
        title = f"{frame.frame_id}  {cam.name}  (boxes in view)"
        png = np.vstack([header(w, title, legend), img])
        out.append(write_png(out_dir / f"{stem}_{cam.name}.png", png))
    return out


def _read_image(cam: Camera, frame_id: str, scale: float) -> np.ndarray:
    img = read_image(cam.image_path, cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"camera image of frame {frame_id} is missing or unreadable", where=cam.image_path,
                        fix="check the dataset root and that the image was copied")
    if img.shape[:2] != (cam.height, cam.width):
        raise DataError(
            f"image is {img.shape[1]}x{img.shape[0]} but camera {cam.name} is calibrated for {cam.width}x{cam.height}",
            where=cam.image_path,
            fix="use the original (unresized) images or fix the camera size in the adapter",
        )
    if scale != 1.0:
        img = cv2.resize(img, (int(round(cam.width * scale)), int(round(cam.height * scale))), interpolation=cv2.INTER_AREA)
    return img
