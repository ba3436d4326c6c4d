"""The boxes of one run stage, per frame, as every export format reads them.

A :class:`Pool` holds the run's ingest frames (in run order) and, per frame, the stage's rows as
one :class:`~labelfactory.boxes.Boxes` (LiDAR frame, box convention of
:mod:`labelfactory.geometry.boxes`) with the fields ``ids``, ``classes``, ``scores``, ``sources``
and ``velocity`` (N, 2) m/s in the LiDAR frame, NaN when unknown (a ``proposals`` stage has no
velocity: all NaN). Frames without rows are kept (empty sets): an export lists every frame.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from labelfactory.boxes import Boxes
from labelfactory.data.frame import Frame
from labelfactory.data.rows import frame_from_row
from labelfactory.geometry.boxes import count_points_in_boxes
from labelfactory.schemas.codecs import read_boxes
from labelfactory.store.run import RunStore


@dataclass
class Pool:
    """``frames``: the ingest frames; ``rows[frame_id]``: that frame's boxes (see the module
    docstring); ``left_out[reason]``: rows a format could not write, counted by the writers."""

    config: object
    stage: str
    run_dir: Path
    frames: list[Frame]
    rows: dict[str, Boxes]
    left_out: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def __iter__(self):
        """``(frame, boxes)`` in run order."""
        return ((f, self.rows[f.frame_id]) for f in self.frames)

    @property
    def num_rows(self) -> int:
        return sum(len(b) for b in self.rows.values())

    def leave_out(self, reason: str, count: int) -> None:
        """Count ``count`` rows a writer did not write, under ``reason`` (reported in ``export.json``)."""
        if count:
            self.left_out[reason] += int(count)

    def write_manifest(self, out_dir: Path, fmt: str) -> Path:
        """``export.json``: format, stage, frame and row counts, rows left out per reason."""
        left = sum(self.left_out.values())
        info = {"format": fmt, "stage": self.stage, "frames": len(self.frames), "rows": self.num_rows,
                "rows_written": self.num_rows - left, "rows_left_out": dict(sorted(self.left_out.items()))}
        path = out_dir / "export.json"
        path.write_text(json.dumps(info, indent=1) + "\n")
        return path


def load_pool(config, stage: str, allow_stale: bool = False) -> Pool:
    """The pool of ``stage`` (a ``labels`` or ``proposals`` stage) of the run of ``config``; the
    store's errors say when the stage (or ingest) has not run. A stage not fresh for ``config`` is
    refused unless ``allow_stale`` (then a warning): :func:`~labelfactory.runtime.planner.require_fresh`."""
    from labelfactory.runtime.planner import require_fresh

    require_fresh(config, [stage], allow_stale)
    store = RunStore(config.run.dir)
    return pool_of_tables(config, stage, store.root, store.read_table("ingest"), store.read_table(stage))


def pool_of_tables(config, stage: str, run_dir: Path, frames_tbl: pa.Table, table: pa.Table) -> Pool:
    """The pool of ``table`` (``labels`` or ``proposals`` rows of ``stage``) over the ingest
    ``frames_tbl``; rows of a frame that is not in ``frames_tbl`` are counted as left out."""
    frames = [frame_from_row(r) for r in frames_tbl.to_pylist()]
    boxes = read_boxes(table, source=stage, where=f"stage {stage} of {run_dir}")
    if not boxes.has("velocity"):
        boxes = boxes.with_fields(velocity=np.full((len(boxes), 2), np.nan))
    by_frame: dict[str, list[int]] = defaultdict(list)
    for i, fid in enumerate(boxes.frame_ids):
        by_frame[fid].append(i)
    rows = {f.frame_id: boxes[np.asarray(by_frame.get(f.frame_id, []), dtype=np.int64)] for f in frames}
    pool = Pool(config, stage, Path(run_dir), frames, rows)
    pool.leave_out("frame not in ingest", sum(len(v) for k, v in by_frame.items() if k not in rows))
    return pool


def points_in(frame: Frame, boxes: Boxes) -> np.ndarray:
    """LiDAR points of ``frame`` inside each box, (N,) int64 (reads the sweep; 0 boxes: no read)."""
    if not len(boxes):
        return np.zeros(0, dtype=np.int64)
    return count_points_in_boxes(frame.points(), boxes.boxes)
