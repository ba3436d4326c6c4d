"""``labelfactory report heldout``: what the factory adds, measured on scenes nothing trained on.

On the held-out frames (``config.holdout``), for the unseen classes of the split (means over the
unseen classes with GT; devkit matching and CVPR-2019 class ranges, as
:func:`labelfactory.report.proposal_report`):

* ``GBS proposals`` (``gbs``): 2D detections lifted to 3D, the factory's starting point;
* ``fused pool`` (``fuse``, its pseudo labels: the seen-GT copies left out);
* ``student`` (``predict``): the LiDAR detector trained on the pool, never shown unseen GT.

Columns: AP (centre distance, mean over 0.5 / 1 / 2 / 4 m), recall and precision at 2 m, and
for the student the nuScenes ``AP_unseen`` of :func:`labelfactory.eval.run.eval_tables`.
Stages that have not run are left out of the table with a line saying so.
"""

from __future__ import annotations

import math
from pathlib import Path

import pyarrow.compute as pc

from labelfactory.data.rows import gt_table
from labelfactory.eval.constants import CVPR_2019_CLASS_RANGE
from labelfactory.eval.tables import markdown_table
from labelfactory.store.run import RunStore

#: (stage, row name) of the table, in order.
ROWS: tuple[tuple[str, str], ...] = (("gbs", "GBS proposals"), ("fuse", "fused pool"), ("predict", "student"))


def _fmt(x) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def heldout_table(config, out_dir: Path | None = None, allow_stale: bool = False) -> str:
    """The Markdown table (plus its header lines); also written to ``RUN/reports/heldout.md``. The
    stages it reads must be fresh for ``config`` unless ``allow_stale`` (then a warning):
    :func:`~labelfactory.runtime.planner.require_fresh`."""
    from labelfactory.eval.run import eval_tables
    from labelfactory.report.pool import held_out_frames
    from labelfactory.report import proposal_report
    from labelfactory.runtime.planner import require_fresh

    store = RunStore(config.run.dir)
    require_fresh(config, ["ingest", *(stage for stage, _ in ROWS if store.has_output(stage))], allow_stale)
    frames_tbl = store.read_table("ingest")
    frames = held_out_frames(frames_tbl, config.holdout)
    split = config.classes.split_obj()
    scenes = sorted({s for s, f in zip(frames_tbl.column("scene_id").to_pylist(), frames_tbl.column("frame_id").to_pylist())
                     if f in set(frames)})
    gt = gt_table(frames_tbl)
    rows, notes = [], []
    for stage, name in ROWS:
        if not store.has_output(stage):
            notes.append(f"{name}: stage {stage} has not run (`labelfactory run --until {stage}`)")
            continue
        labels = store.read_table(stage)
        if "source" in labels.column_names:
            labels = labels.filter(pc.not_equal(labels["source"], "gt"))
        group = proposal_report(gt, labels, split, frames=frames, class_range=dict(CVPR_2019_CLASS_RANGE)).groups["unseen"]
        ap_nus = eval_tables(frames_tbl, labels, frames).ap_unseen(split) if stage == "predict" else None
        rows.append([name, _fmt(group.ap), _fmt(group.recall), _fmt(group.precision), _fmt(ap_nus)])
    head = [f"{len(frames)} held-out frames ({', '.join(scenes)}), unseen classes ({', '.join(split.unseen)})",
            "AP", "recall@2m", "precision@2m", "AP_unseen (nuScenes)"]
    text = "\n".join([markdown_table(head, rows), *(f"- {n}" for n in notes)]) + "\n"
    out = Path(out_dir or store.reports_dir("heldout"))
    out.mkdir(parents=True, exist_ok=True)
    (out / "heldout.md").write_text(text)
    return text
