"""``nuscenes-submission``: the detection results JSON that nuscenes-devkit's ``DetectionEval`` reads.

Writes ``results_<stage>.json`` in the format of :mod:`labelfactory.eval.export` (global frame,
``size`` as (w, l, h), quaternion rotation, OpenPCDet's attribute heuristic), one entry per
ingest frame (sample token = frame id), empty frames included. At most 500 boxes per sample
(the devkit's limit): a frame with more keeps its highest-scoring 500, the rest are counted in
``export.json`` as left out.

Unknown velocity (NaN ``vx, vy``: every pool box but the GT copies) is written as
``[NaN, NaN]``, never ``[0, 0]``: the devkit reads the file with Python's :mod:`json` (which
accepts ``NaN``), its ``velocity_l2`` is then NaN and its NaN-aware ``cummean`` leaves the box out
of the AVE (AVE = 1 when no box has a velocity), exactly what ``labelfactory eval`` scores; a
``[0, 0]`` would be scored as a real estimate ("standing still"). Such a file is not strict JSON
(a JavaScript parser rejects ``NaN``). The attribute of a box of unknown velocity is the
heuristic's at zero speed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from labelfactory.eval.export import FrameDetections, nuscenes_submission
from labelfactory.export import ExportFormat
from labelfactory.export.pool import Pool

#: the devkit's limit of boxes per sample.
MAX_BOXES_PER_SAMPLE = 500


def write(pool: Pool, out_dir: Path) -> list[Path]:
    frames, unknown = [], {}
    for frame, b in pool:
        if len(b) > MAX_BOXES_PER_SAMPLE:
            pool.leave_out(f"more than {MAX_BOXES_PER_SAMPLE} boxes in a sample (lowest scores)", len(b) - MAX_BOXES_PER_SAMPLE)
            b = b[np.sort(np.argsort(-b.scores, kind="stable")[:MAX_BOXES_PER_SAMPLE])]
        known = np.all(np.isfinite(b.velocity), axis=1)
        unknown[frame.frame_id] = np.flatnonzero(~known)
        frames.append(FrameDetections(frame.frame_id, b.boxes, b.classes.astype(str), b.scores, frame.lidar2ego,
                                      frame.ego2global, np.where(known[:, None], b.velocity, 0.0)))
    payload = nuscenes_submission(frames)
    for token, rows in unknown.items():
        for i in rows:
            payload["results"][token][i]["velocity"] = [float("nan"), float("nan")]
    path = out_dir / f"results_{pool.stage}.json"
    path.write_text(json.dumps(payload))
    return [path]


FORMAT = ExportFormat("nuscenes-submission", write, "nuScenes detection results JSON (devkit DetectionEval)")
