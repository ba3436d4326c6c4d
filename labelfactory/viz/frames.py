"""Render whole frames (BEV + cameras) from Arrow label tables: the body of ``labelfactory viz``.

Label tables are any ``schemas.LABELS`` or ``schemas.PROPOSALS`` table (or a subset of their
columns): ``frame_id``, ``class_name``, ``x, y, z, l, w, h, yaw`` and a source from the
``source`` column (labels) or the ``method`` column (proposals, e.g. ``gbs:fnp``).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.data.frame import Frame
from labelfactory.errors import SchemaError
from labelfactory.geometry.boxes import BOX_COLUMNS
from labelfactory.schemas.codecs import box_array
from labelfactory.viz.bev import render_bev
from labelfactory.viz.camera import MIN_WIDTH_PX, render_cameras


def table_boxes(
    table: pa.Table, *, default_source: str = "", where: str = "label table"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes of a label/proposal table: ``boxes`` (N, 7) float64, ``classes`` (N,) and ``sources`` (N,).

    The source is the ``source`` column, else ``method``, else ``default_source``. Raises
    :class:`SchemaError` naming ``where`` when box or class columns are missing.
    """
    missing = [c for c in ("class_name", *BOX_COLUMNS) if c not in table.column_names]
    if missing:
        raise SchemaError(f"missing columns {missing} (has {table.column_names})", where=where,
                          fix="pass a table in schemas.LABELS or schemas.PROPOSALS")
    boxes = box_array(table)
    classes = np.asarray(table.column("class_name").to_pylist(), dtype=object)
    for col in ("source", "method"):
        if col in table.column_names:
            sources = np.asarray(table.column(col).to_pylist(), dtype=object)
            break
    else:
        sources = np.full(table.num_rows, default_source, dtype=object)
    return boxes, classes, sources


def frame_rows(table: pa.Table | None, frame_id: str) -> pa.Table | None:
    """Rows of ``table`` whose ``frame_id`` equals ``frame_id`` (None stays None)."""
    if table is None:
        return None
    if "frame_id" not in table.column_names:
        raise SchemaError(f"label table has no frame_id column (has {table.column_names})",
                          where=f"labels of frame {frame_id}",
                          fix="pass a table in schemas.LABELS or schemas.PROPOSALS")
    return table.filter(pc.equal(table.column("frame_id"), frame_id))


def render_frame(
    frame: Frame,
    labels: pa.Table | None,
    out_dir: str | Path,
    *,
    cameras: bool = True,
    range_m: float = 60.0,
    px_per_m: float = 8.0,
    camera_scale: float = 0.5,
    min_camera_width: int = MIN_WIDTH_PX,
    default_source: str = "",
    title: str = "",
) -> list[Path]:
    """Write ``<frame_id>_bev.png`` and (when ``cameras``) one PNG per camera for one frame.

    ``labels``: a label/proposal table (rows of other frames are ignored) or None for GT only.
    GT comes from ``frame.gt``. Camera PNGs are ``camera_scale`` times the image size, at least
    ``min_camera_width`` pixels wide. Returns the written paths, BEV first.
    """
    out_dir = Path(out_dir)
    rows = frame_rows(labels, frame.frame_id)
    if rows is None:
        boxes, classes, sources = np.zeros((0, 7)), np.zeros(0, dtype=object), np.zeros(0, dtype=object)
    else:
        boxes, classes, sources = table_boxes(rows, default_source=default_source, where=f"labels of frame {frame.frame_id}")
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", frame.frame_id)
    bev = render_bev(
        frame.points(), frame.gt.boxes, frame.gt.classes, boxes, classes, sources, out_dir / f"{stem}_bev.png",
        range_m=range_m, px_per_m=px_per_m, title=title or f"{frame.dataset} {frame.frame_id}".strip(),
        lidar2ego=frame.lidar2ego,
    )
    paths = [bev]
    if cameras and frame.cameras:
        paths += render_cameras(frame, boxes, classes, sources, out_dir, gt_boxes=frame.gt.boxes,
                                gt_classes=frame.gt.classes, scale=camera_scale, min_width=min_camera_width)
    return paths


def render_frames(frames: Iterable[Frame], labels: pa.Table | None, out_dir: str | Path, **kwargs) -> list[Path]:
    """:func:`render_frame` for each frame into one folder (the ``viz --frames`` quick-scroll set)."""
    out: list[Path] = []
    for frame in frames:
        out += render_frame(frame, labels, out_dir, **kwargs)
    return out
