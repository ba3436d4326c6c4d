"""Small GT / proposal tables for the report tests."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

BOX_COLS = ("x", "y", "z", "l", "w", "h", "yaw")
SIZES = {"car": (4.5, 1.9, 1.6), "truck": (7.0, 2.5, 3.0), "pedestrian": (0.7, 0.7, 1.8), "bus": (11.0, 2.6, 3.2)}


def gt_table(frames=("f0", "f1", "f2"), classes=("car", "truck", "pedestrian", "bus"), per_class: int = 2) -> pa.Table:
    """GT boxes 15 m apart along x (no two within 4 m), ``per_class`` of each class per frame."""
    rows = []
    for fi, f in enumerate(frames):
        k = 0
        for c in classes:
            for _ in range(per_class):
                l, w, h = SIZES[c]
                rows.append(dict(frame_id=f, class_name=c, x=-40.0 + 15.0 * k, y=2.0 * fi, z=0.0, l=l, w=w, h=h,
                                 yaw=0.1 * k, num_points=20))
                k += 1
    return pa.Table.from_pylist(rows)


def as_proposals(gt: pa.Table, seed: int = 0, **column_overrides) -> pa.Table:
    """Proposals equal to ``gt`` (scores random in (0.2, 1)); overrides replace columns."""
    rng = np.random.default_rng(seed)
    cols = {c: gt.column(c) for c in ("frame_id", "class_name", *BOX_COLS)}
    cols["score"] = pa.array(rng.uniform(0.2, 1.0, gt.num_rows), pa.float32())
    cols["method"] = pa.array(["gbs:default"] * gt.num_rows)
    cols.update({k: pa.array(v) for k, v in column_overrides.items()})
    return pa.table(cols)


def boxes_table(frame: str, boxes: np.ndarray, classes, scores, num_points: int | None = None) -> pa.Table:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    cols = {"frame_id": [frame] * len(boxes), "class_name": list(classes), **{c: boxes[:, i] for i, c in enumerate(BOX_COLS)}}
    if num_points is not None:
        cols["num_points"] = np.full(len(boxes), num_points, dtype=np.int32)
    else:
        cols["score"] = np.asarray(scores, dtype=np.float32)
    return pa.table(cols)


def empty_proposals() -> pa.Table:
    return pa.table({"frame_id": pa.array([], pa.string()), "class_name": pa.array([], pa.string()),
                     **{c: pa.array([], pa.float32()) for c in BOX_COLS}, "score": pa.array([], pa.float32())})
