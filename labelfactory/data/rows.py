"""Frame <-> ``frames`` row codec (schemas.FRAMES). Sensor data stays on disk, referenced by path.

Paths are stored as UTF-8 text: a sensor file whose name is not valid UTF-8 is a
:class:`~labelfactory.errors.DataError` naming it (escaped) and asking for a rename.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from labelfactory.data.frame import Camera, Frame, GTBoxes
from labelfactory.data.lidar import lidar_format
from labelfactory.data.sweeps import Sweep
from labelfactory.errors import DataError
from labelfactory.geometry.boxes import BOX_COLUMNS
from labelfactory.schemas import FRAMES


def _text_path(path: object, what: str, frame_id: str) -> str:
    """``path`` as a str the frame index can store (valid UTF-8)."""
    text = str(path)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        shown = text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
        raise DataError(f"{what} of frame {frame_id} has a file name that is not valid UTF-8", where=shown,
                        fix="rename the file (and its dataset record) to a UTF-8 name") from None
    return text


def frame_to_row(frame: Frame, num_points: int, points_dropped: int = 0) -> dict:
    """The ``frames`` row of ``frame``: ``num_points`` points read, ``points_dropped`` left out as
    farther than ``frame.max_range`` (None: written as the format's range)."""
    gt = frame.gt
    return {
        "frame_id": frame.frame_id,
        "scene_id": frame.scene_id,
        "timestamp": int(frame.timestamp),
        "dataset": frame.dataset,
        "lidar_path": _text_path(frame.lidar_path, "the lidar file", frame.frame_id),
        "lidar_format": frame.lidar_format,
        "num_points": int(num_points),
        "points_dropped": int(points_dropped),
        "max_range": float(lidar_format(frame.lidar_format).max_range if frame.max_range is None else frame.max_range),
        "lidar2ego": np.asarray(frame.lidar2ego, dtype=np.float64).reshape(-1).tolist(),
        "ego2global": np.asarray(frame.ego2global, dtype=np.float64).reshape(-1).tolist(),
        "nsweeps": int(frame.nsweeps),
        "sweeps": [{"lidar_path": _text_path(sw.lidar_path, "a past lidar sweep", frame.frame_id), "timestamp": sw.timestamp,
                    "sweep2lidar": sw.sweep2lidar.reshape(-1).tolist()} for sw in frame.sweeps],
        "cameras": [
            {
                "name": c.name,
                "image_path": _text_path(c.image_path, f"the {c.name} image", frame.frame_id),
                "K": c.K.reshape(-1).tolist(),
                "lidar2cam": c.lidar2cam.reshape(-1).tolist(),
                "width": int(c.width),
                "height": int(c.height),
            }
            for c in frame.cameras
        ],
        "gt": [
            {
                "gt_id": str(gt.ids[i]),
                "class_name": str(gt.classes[i]),
                **{col: float(gt.boxes[i, j]) for j, col in enumerate(BOX_COLUMNS)},
                "num_points": int(gt.num_points[i]),
                "vx": float(gt.velocity[i, 0]),
                "vy": float(gt.velocity[i, 1]),
                "attribute": str(gt.attributes[i]),
            }
            for i in range(len(gt))
        ],
    }


def frames_table(rows: list[dict]) -> pa.Table:
    return pa.Table.from_pylist(rows, schema=FRAMES)


def frame_from_row(row: dict) -> Frame:
    """Rebuild a :class:`Frame` from a ``frames`` row (as from ``table.to_pylist()``)."""
    cams = tuple(
        Camera(
            name=c["name"],
            image_path=c["image_path"],
            K=np.asarray(c["K"], dtype=np.float64).reshape(3, 3),
            lidar2cam=np.asarray(c["lidar2cam"], dtype=np.float64).reshape(4, 4),
            width=int(c["width"]),
            height=int(c["height"]),
        )
        for c in row["cameras"]
    )
    g = row["gt"] or []
    boxes = np.array([[b[c] for c in BOX_COLUMNS] for b in g], dtype=np.float64).reshape(-1, 7)
    gt = GTBoxes(
        boxes=boxes,
        classes=np.array([b["class_name"] for b in g], dtype=object),
        num_points=np.array([b["num_points"] for b in g], dtype=np.int64),
        ids=np.array([b["gt_id"] for b in g], dtype=object),
        velocity=np.array([[b["vx"], b["vy"]] for b in g], dtype=np.float64).reshape(-1, 2),
        attributes=np.array([b.get("attribute") or "" for b in g], dtype=object),
    )
    return Frame(
        frame_id=row["frame_id"],
        scene_id=row["scene_id"],
        timestamp=int(row["timestamp"]),
        lidar_path=row["lidar_path"],
        lidar_format=row["lidar_format"],
        cameras=cams,
        gt=gt,
        lidar2ego=np.asarray(row["lidar2ego"], dtype=np.float64).reshape(4, 4),
        ego2global=np.asarray(row["ego2global"], dtype=np.float64).reshape(4, 4),
        dataset=row["dataset"],
        max_range=row.get("max_range"),
        nsweeps=int(row.get("nsweeps") or 1),
        sweeps=tuple(Sweep(sw["lidar_path"], sw["timestamp"], np.asarray(sw["sweep2lidar"], dtype=np.float64).reshape(4, 4))
                     for sw in row.get("sweeps") or ()),
    )


def gt_table(frames_tbl: pa.Table) -> pa.Table:
    """Flatten the nested ``gt`` column: one row per GT box with ``frame_id`` (for reports, duckdb)."""
    rows = []
    for fid, gts in zip(frames_tbl.column("frame_id").to_pylist(), frames_tbl.column("gt").to_pylist()):
        for g in gts or []:
            rows.append({"frame_id": fid, **g})
    if not rows:
        fields = [pa.field("frame_id", pa.string())] + list(FRAMES.field("gt").type.value_type)
        return pa.schema(fields).empty_table()
    return pa.Table.from_pylist(rows)
