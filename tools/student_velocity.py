"""The student's velocity on held-out frames: the measurement behind ``student.model.with_velocity``.

    .venv/bin/python tools/student_velocity.py CONFIG OUT_DIR [section.key=value ...]

Runs the config's ``ingest`` (overrides after ``OUT_DIR``, as ``labelfactory run --set`` takes
them), trains the student stage's ``fit`` on seen GT (``student.labels = "seen_gt"``, HPD off: its
targets are seen GT with GT velocity, and the stage then reads no stage but ingest, so no 2D
detector, GBS or teacher has to run) into ``OUT_DIR/artifact``, runs the predict stage's
``run_frame`` on the held-out frames and prints their nuScenes metrics as JSON: mAP, NDS, the TP
errors (mAVE), per-class AVE, and the AVE the same boxes would score with velocity 0 (the error a
head must beat to be worth its loss).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa


def zero_velocity(pred: pa.Table) -> pa.Table:
    """``pred`` with ``vx = vy = 0`` on every row."""
    for name in ("vx", "vy"):
        pred = pred.set_column(pred.schema.get_field_index(name), pred.schema.field(name),
                               pa.array(np.zeros(pred.num_rows), pa.float32()))
    return pred


def main(argv: list[str]) -> None:
    from labelfactory.config import load_config
    from labelfactory.data.rows import frame_from_row
    from labelfactory.eval.run import eval_tables
    from labelfactory.report.pool import held_out_frames
    from labelfactory.runtime.runner import Runner
    from labelfactory.runtime.stage import FitContext, FrameContext
    from labelfactory.stages import predict as predict_stage
    from labelfactory.stages import student as student_stage
    from labelfactory.store.shards import read_stage

    cfg = load_config(argv[0], ['student.labels="seen_gt"', "student.model.hpd.enabled=false", *argv[2:]])
    out = Path(argv[1])
    runner = Runner(cfg)
    try:
        runner.run(until="ingest")
    finally:
        runner.close()
    frames_tbl = read_stage(Path(cfg.run.dir) / "ingest")
    frames = [frame_from_row(r) for r in frames_tbl.to_pylist()]
    shutil.rmtree(out, ignore_errors=True)
    (out / "artifact").mkdir(parents=True)
    (out / "work").mkdir()

    def no_read(name: str):
        raise RuntimeError(f"the seen_gt student reads no {name}")

    t0 = time.time()
    student_stage.fit(FitContext(cfg.student, cfg, out / "artifact", out / "work", {}, no_read, lambda: iter(frames)))
    fit_seconds = time.time() - t0
    artifacts = {"student": out / "artifact"}
    state = predict_stage.setup(cfg.predict, cfg, artifacts)
    val = sorted(held_out_frames(frames_tbl, cfg.holdout))
    pred = pa.concat_tables([predict_stage.run_frame(FrameContext(f.frame_id, f, cfg.predict, cfg, {}, artifacts, state))
                             for f in frames if f.frame_id in set(val)])
    metrics = eval_tables(frames_tbl, pred, val, cfg.dataset)
    at_zero = eval_tables(frames_tbl, zero_velocity(pred), val, cfg.dataset)
    info = json.loads((out / "artifact" / "model.json").read_text())

    def ave(m) -> dict[str, float]:
        return {c: round(m.label_tp_errors[c]["vel_err"], 3) for c in m.classes if np.isfinite(m.label_tp_errors[c]["vel_err"])}

    print(json.dumps({
        "sweeps": cfg.dataset.sweeps, "with_velocity": cfg.student.model.with_velocity, "time_lag": info["time_lag"],
        "steps": info["steps"], "fit_s": round(fit_seconds), "val_frames": len(val), "velocity_targets": info["velocity_targets"],
        "mAP": round(metrics.mean_ap, 4), "NDS": round(metrics.nd_score, 4),
        **{k: round(v, 4) for k, v in metrics.tp_errors.items()},
        "AVE": ave(metrics), "mAVE_if_zero_velocity": round(at_zero.tp_errors["vel_err"], 4), "AVE_if_zero_velocity": ave(at_zero),
        "AP": {c: round(v, 4) for c, v in metrics.mean_dist_aps.items() if v > 0},
    }, indent=1))


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    main(sys.argv[1:])
