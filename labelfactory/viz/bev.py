"""Bird's-eye-view PNG of one frame: LiDAR points, ego, range rings, GT and labels by source.

View convention (a true top view of the right-handed lidar frame, not mirrored): +x points up
the image, +y points left, the sensor origin is the centre of the square map. A lidar point
``(x, y)`` lands at column ``u = (range_m - y) * px_per_m`` and row
``v = header + (range_m - x) * px_per_m`` (see :class:`BevView`). Rendering is pure OpenCV on a
numpy canvas: no display, no GPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from labelfactory.errors import DataError
from labelfactory.geometry.boxes import bev_corners, transform_boxes, transform_points
from labelfactory.viz.colors import BACKGROUND_RGB, EGO_RGB, GT_SOURCE, RING_RGB, rgb_to_bgr, source_bgr
from labelfactory.viz.draw import (
    HEADER_LINE_PX,
    LabelPlacer,
    box_layer,
    header,
    legend_entries,
    source_layers,
    write_png,
)

#: Ego footprint drawn at the origin, (l, w) metres (a mid-size car).
EGO_SIZE_M = (4.5, 1.9)
RING_STEP_M = 10.0
#: Height window (lidar z, metres) mapped to the grey ramp of the points: low = light, high = dark.
POINT_Z_RANGE = (-2.5, 1.5)


@dataclass(frozen=True)
class BevView:
    """Metric-to-pixel map of the BEV canvas.

    ``range_m``: half-width of the square map in metres. ``px_per_m``: resolution.
    ``top``: rows above the map (the title/legend header).
    """

    range_m: float = 60.0
    px_per_m: float = 8.0
    top: int = 2 * HEADER_LINE_PX

    @property
    def side_px(self) -> int:
        """Side of the square map in pixels."""
        return int(round(2.0 * self.range_m * self.px_per_m))

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Lidar-frame ``xy`` (..., 2) metres -> float pixel ``(u, v)`` (..., 2) of the full PNG."""
        xy = np.asarray(xy, dtype=np.float64)
        u = (self.range_m - xy[..., 1]) * self.px_per_m
        v = self.top + (self.range_m - xy[..., 0]) * self.px_per_m
        return np.stack([u, v], axis=-1)

    def to_pixel_int(self, xy: np.ndarray) -> np.ndarray:
        """As :meth:`to_pixel`, rounded to int32 pixel indices (what the renderer draws)."""
        return np.round(self.to_pixel(xy)).astype(np.int32)

    def contains(self, uv: np.ndarray) -> np.ndarray:
        """(...) bool: pixel ``uv`` (..., 2) lies on the map (not in the header, not outside)."""
        uv = np.asarray(uv)
        return ((uv[..., 0] >= 0) & (uv[..., 0] < self.side_px) & (uv[..., 1] >= self.top)
                & (uv[..., 1] < self.top + self.side_px))


def render_bev(
    points: np.ndarray | None,
    gt_boxes: np.ndarray | None,
    gt_classes,
    labels_boxes: np.ndarray | None,
    label_classes,
    label_sources,
    out_png: str | Path,
    range_m: float = 60.0,
    px_per_m: float = 8,
    title: str = "",
    *,
    show_names: bool = True,
    lidar2ego: np.ndarray | None = None,
) -> Path:
    """Render a BEV PNG and return its path.

    ``points``: (P, >=3) lidar-frame points (x, y, z, ...) or None. ``gt_boxes``: (N, 7) GT in
    the box convention, drawn in the GT colour; ``gt_classes`` (N,) names. ``labels_boxes``:
    (M, 7) labels/proposals, ``label_classes`` (M,) names, ``label_sources`` (M,) source strings
    (``gbs``, ``local``, ``global``, ``discovery``, ``student``; ``gbs:fnp`` style suffixes share
    the family colour). Boxes show a heading tick from the centre to the front face; class
    names are written next to boxes whose centre is in view when ``show_names``.
    ``range_m``/``px_per_m`` as in :class:`BevView`. ``lidar2ego`` (4, 4) orients the ego
    footprint and its forward arrow (nuScenes LIDAR_TOP looks along +y); identity when None.
    """
    out_png = Path(out_png)
    if range_m <= 0 or px_per_m <= 0:
        raise DataError(f"range_m and px_per_m must be positive, got {range_m}, {px_per_m}", where=out_png,
                        fix="pass a positive map range and resolution")
    view = BevView(float(range_m), float(px_per_m))
    gt, gt_names = box_layer(gt_boxes, gt_classes, "gt_boxes", out_png)
    labels, label_names = box_layer(labels_boxes, label_classes, "labels_boxes", out_png)
    layers = [(GT_SOURCE, gt, gt_names)] + source_layers(labels, label_names, label_sources, out_png)

    side = view.side_px
    canvas = np.full((view.top + side, side, 3), rgb_to_bgr(BACKGROUND_RGB), dtype=np.uint8)
    _draw_rings(canvas, view)
    if points is not None:
        _draw_points(canvas, view, points, out_png)
    _draw_ego(canvas, view, np.eye(4) if lidar2ego is None else np.asarray(lidar2ego, dtype=np.float64))

    # GT under labels; label sources in legend order so colours layer the same way every time.
    named: list[tuple[np.ndarray, str, tuple[int, int, int]]] = []
    drawn: dict[str, int] = {}
    for fam, boxes, names in layers:
        if len(boxes) == 0:
            drawn[fam] = 0
            continue
        color, thickness = source_bgr(fam), 2 if fam == GT_SOURCE else 1
        footprint = bev_corners(boxes)  # (K, 4, 2) metres
        corners = view.to_pixel_int(footprint)
        in_map = view.contains(corners).any(axis=1)
        drawn[fam] = int(in_map.sum())
        cv2.polylines(canvas, list(corners[in_map]), True, color, thickness, cv2.LINE_8)
        centre = view.to_pixel_int(boxes[in_map, :2])
        front = view.to_pixel_int(0.5 * (footprint[in_map, 0] + footprint[in_map, 1]))
        for c, f in zip(centre, front):
            cv2.line(canvas, (int(c[0]), int(c[1])), (int(f[0]), int(f[1])), color, thickness, cv2.LINE_8)
        named.extend((corners[k], str(names[k]), color) for k in np.flatnonzero(in_map) if names[k])
    # Class names last, so no box edge crosses a name; decluttered (see LabelPlacer).
    if show_names:
        placer = LabelPlacer(canvas, 0.35, (0, view.top, side, view.top + side))
        for corner_px, name, color in named:
            top = corner_px[np.argmin(corner_px[:, 1])]
            placer.place(name, (top[0] + 3, top[1] - 4), color)

    legend = legend_entries(drawn)
    caption = title or "BEV"
    caption += f"  |  +x up, +y left, rings every {RING_STEP_M:g} m  (boxes in view)"
    canvas[: view.top] = header(side, caption, legend)
    return write_png(out_png, canvas)


def _draw_rings(canvas: np.ndarray, view: BevView) -> None:
    origin = tuple(int(t) for t in view.to_pixel_int(np.zeros(2)))
    color = rgb_to_bgr(RING_RGB)
    r = RING_STEP_M
    while r <= view.range_m * np.sqrt(2.0):
        radius = int(round(r * view.px_per_m))
        cv2.circle(canvas, origin, radius, color, 1, cv2.LINE_AA)
        label_at = view.to_pixel_int(np.array([r, 0.0]))
        if r <= view.range_m - 1.0:
            cv2.putText(canvas, f"{r:g} m", (int(label_at[0]) + 3, int(label_at[1]) - 3), cv2.FONT_HERSHEY_SIMPLEX,
                        0.35, (150, 150, 150), 1, cv2.LINE_AA)
        r += RING_STEP_M


def _draw_points(canvas: np.ndarray, view: BevView, points: np.ndarray, where: Path) -> None:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f"points must be (P, >=3), got shape {pts.shape}", where=where, fix="pass the frame's lidar points")
    pts = pts[np.all(np.isfinite(pts[:, :3]), axis=1)]
    uv = view.to_pixel_int(pts[:, :2])
    side = view.side_px
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < side) & (uv[:, 1] >= view.top) & (uv[:, 1] < view.top + side)
    z = pts[ok, 2].astype(np.float64)
    lo, hi = POINT_Z_RANGE
    shade = (200.0 - 160.0 * np.clip((z - lo) / (hi - lo), 0.0, 1.0)).astype(np.uint8)
    # Higher points last so they win where several share a pixel.
    order = np.argsort(z, kind="stable")
    canvas[uv[ok][order, 1], uv[ok][order, 0]] = shade[order, None]


def ego_arrow(view: BevView, lidar2ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel ``(base, tip)`` of the ego's forward arrow: along ego +x (the vehicle's forward axis),
    seen in the lidar frame through ``lidar2ego`` (nuScenes LIDAR_TOP: lidar +y; KITTI: +x)."""
    l = EGO_SIZE_M[0]
    ends = transform_points(np.array([[l / 2 - 0.5, 0, 0], [l / 2 + 1.5, 0, 0]]), np.linalg.inv(lidar2ego))
    base, tip = view.to_pixel_int(ends[:, :2])
    return base, tip


def _draw_ego(canvas: np.ndarray, view: BevView, lidar2ego: np.ndarray) -> None:
    """Ego footprint centred on the ego origin, pointing along ego +x, in the lidar frame."""
    ego2lidar = np.linalg.inv(lidar2ego)
    l, w = EGO_SIZE_M
    ego = transform_boxes(np.array([[0.0, 0.0, 0.0, l, w, 1.5, 0.0]]), ego2lidar)
    corners = view.to_pixel_int(bev_corners(ego))
    color = rgb_to_bgr(EGO_RGB)
    cv2.fillPoly(canvas, list(corners), (60, 60, 60))
    cv2.polylines(canvas, list(corners), True, color, 1, cv2.LINE_8)
    base, tip = ego_arrow(view, lidar2ego)
    cv2.arrowedLine(canvas, (int(base[0]), int(base[1])), (int(tip[0]), int(tip[1])), color, 2, cv2.LINE_AA, tipLength=0.4)
