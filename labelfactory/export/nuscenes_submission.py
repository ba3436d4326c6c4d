"""``nuscenes-submission``: the detection results JSON that nuscenes-devkit's ``DetectionEval`` reads.

Writes ``results_<stage>.json`` in the format of :mod:`labelfactory.eval.export` (global frame,
``size`` as (w, l, h), quaternion rotation), one entry per ingest frame (sample token = frame id),
empty frames included. At most 500 boxes per sample (the devkit's limit): a frame with more keeps
its highest-scoring 500, the rest are counted in ``export.json`` as left out.

Velocity and attribute:

* Unknown velocity (NaN ``vx, vy``: a pool box without a track, a prediction without a velocity
  head) is written as ``[NaN, NaN]``, never ``[0, 0]``. The submission format has no "unknown";
  NaN is the least wrong value it can hold: the devkit reads the file with Python's :mod:`json`
  (which accepts ``NaN``), does not check velocities for NaN, and leaves such a match out of the
  AVE (its NaN-aware ``cummean``; AVE = 1 for a class none of whose matches has a velocity), which
  is what ``labelfactory eval`` scores. ``[0, 0]`` would be scored as "standing still", an AVE
  equal to the GT speed. Such a file is not strict JSON (a JavaScript parser rejects ``NaN``).
* ``attribute_name`` from the global speed
  (:func:`labelfactory.eval.export.default_attributes`, CenterPoint's / OpenPCDet's rule:
  vehicles moving / stopped / parked, pedestrians moving / standing, cycles with / without rider);
  a box of unknown velocity gets its class's most frequent nuScenes attribute.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from labelfactory.eval.export import FrameDetections, write_nuscenes_submission
from labelfactory.export import NUSCENES_KINDS, ExportFormat
from labelfactory.export.pool import Pool

#: the devkit's limit of boxes per sample.
MAX_BOXES_PER_SAMPLE = 500


def write(pool: Pool, out_dir: Path) -> list[Path]:
    frames = []
    for frame, b in pool:
        if len(b) > MAX_BOXES_PER_SAMPLE:
            pool.leave_out(f"more than {MAX_BOXES_PER_SAMPLE} boxes in a sample (lowest scores)", len(b) - MAX_BOXES_PER_SAMPLE)
            b = b[np.sort(np.argsort(-b.scores, kind="stable")[:MAX_BOXES_PER_SAMPLE])]
        frames.append(FrameDetections(frame.frame_id, b.boxes, b.classes.astype(str), b.scores, frame.lidar2ego,
                                      frame.ego2global, b.velocity))
    return [write_nuscenes_submission(out_dir / f"results_{pool.stage}.json", frames)]


FORMAT = ExportFormat("nuscenes-submission", write, "nuScenes detection results JSON (devkit DetectionEval)",
                      dataset_kinds=NUSCENES_KINDS)
