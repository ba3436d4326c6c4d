"""GBS (or discovery) with 1 / 3 / 10 LiDAR sweeps (``gbs.sweeps``) on synthetic novel4: unseen AP,
recall@2m and mean 3D IoU, static and moving objects apart.

Dataset: synthetic, generated with ``lidar_sweeps = true`` (the nine 20 Hz sweeps between two 2 Hz
keyframes, moving actors moved), read with ``dataset.sweeps`` = the largest ``--sweeps`` value.
One run directory: ``ingest`` and ``detect2d`` (simulated detector, default noise) run once, then
the ``--stage`` (``gbs``, or ``discovery``) once per ``--sweeps`` value ``k`` with
``<stage>.sweeps = k`` (its config hash changes, so the runner recomputes it on the same
detections). ``sweeps = 1`` reads the keyframe file alone, exactly what a ``dataset.sweeps = 1``
run lifts.

Scoring, unseen classes of the split, as ``labelfactory report proposals`` filters (devkit
greedy matching by score, the CVPR 2019 class ranges, GT without keyframe LiDAR points dropped):

* ``AP``: nuScenes mean AP over the 0.5 / 1 / 2 / 4 m centre thresholds, mean over the unseen
  classes (:func:`labelfactory.report.proposal_report`'s unseen group);
* ``R@2m``: share of the unseen GT matched at 2 m (class-aware, over all proposals, no score cut);
* ``IoU``: mean 3D IoU of each unseen GT with its 2 m match, 0 when unmatched (the convention of
  the README's real-lifting table);
* each for all GT, ``static`` (GT speed below :data:`MOVING_SPEED`) and ``moving`` (at or above);
  GT without a velocity is in neither (counted in the header line);
* ``s/frame``: the stage's wall time per frame (one process).

    OMP_NUM_THREADS=1 .venv/bin/python bench/sweeps.py [--frames 72] [--scenes 4] [--seed 0] [--sweeps 1,3,10]
        [--stage gbs|discovery] [--out runs/sweeps]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

from labelfactory.data.synthetic.cli_args import add_smoke_arg, add_synthetic_args  # noqa: E402

#: m/s; a GT box at least this fast is "moving" (0.45 s of 10 sweeps smear it by >= 0.22 m).
MOVING_SPEED = 0.5
UPSTREAM = ("ingest", "detect2d")


def overrides(args: argparse.Namespace, sweeps: int) -> list[str]:
    """``--set`` style overrides of the run with ``<stage>.sweeps = sweeps``."""
    synth = (f"{{frames = {args.frames}, scenes = {args.scenes}, seed = {args.seed}, width = {args.width}, "
             f"height = {args.height}, lidar_sweeps = true}}")
    return [
        'run.name="sweeps"', f'run.dir="{args.out / "run"}"', f"run.shard_size={args.shard_size}",
        'dataset.kind="synthetic"', f'dataset.root="{args.out / "data"}"', f"dataset.synth={synth}",
        f"dataset.sweeps={max(args.sweeps)}", f'classes.split="{args.split}"', 'detect2d.backend="simulated"',
        f"{args.stage}.sweeps={sweeps}",
    ]


def run_stage(args: argparse.Namespace, sweeps: int) -> tuple[pa.Table, pa.Table, float]:
    """``(ingest rows, stage rows, stage seconds)`` of the run with ``<stage>.sweeps = sweeps``."""
    from labelfactory.config import load_config
    from labelfactory.runtime.runner import Runner
    from labelfactory.stages import all_stages
    from labelfactory.store.run import RunStore

    cfg = load_config(None, overrides(args, sweeps))
    registered = all_stages()
    runner = Runner(cfg, stages={name: registered[name] for name in (*UPSTREAM, args.stage)})
    try:
        results = runner.run(until=args.stage, force=[args.stage])
    finally:
        runner.close()
    store = RunStore(args.out / "run")
    seconds = sum(r.seconds for r in results if r.stage == args.stage)
    return store.read_table("ingest"), store.read_table(args.stage), seconds


def _eval_boxes(table: pa.Table, rows: np.ndarray, score: bool):
    from labelfactory.eval.boxes import EvalBoxes
    from labelfactory.geometry.boxes import BOX_COLUMNS

    boxes = np.stack([table.column(c).to_numpy(zero_copy_only=False) for c in BOX_COLUMNS], axis=1)[rows]
    names = np.asarray(table.column("class_name").to_pylist(), dtype=object)[rows]
    frames = np.asarray(table.column("frame_id").to_pylist(), dtype=object)[rows]
    scores = table.column("score").to_numpy(zero_copy_only=False)[rows] if score else None
    return EvalBoxes.from_boxes(frames, names, boxes, score=scores), boxes.astype(np.float64)


def matched_iou(gt: pa.Table, props: pa.Table, unseen: tuple[str, ...], frames: list[str]):
    """``(speed, matched, iou)`` per scored unseen GT row: its BEV speed (m/s, NaN unknown), whether
    it has a 2 m match and the 3D IoU with that match (0 unmatched)."""
    from labelfactory.eval.constants import CVPR_2019_CLASS_RANGE
    from labelfactory.eval.filter import class_range_mask
    from labelfactory.eval.matching import SampleIndex, center_distance, match
    from labelfactory.geometry.iou import iou_3d_paired

    g_name = np.asarray(gt.column("class_name").to_pylist(), dtype=object)
    g_rows = np.flatnonzero(np.isin(g_name, unseen) & (gt.column("num_points").to_numpy() > 0))
    p_name = np.asarray(props.column("class_name").to_pylist(), dtype=object)
    p_rows = np.flatnonzero(np.isin(p_name, unseen))
    g_eval, g_boxes = _eval_boxes(gt.append_column("score", pa.array(np.zeros(gt.num_rows))), g_rows, False)
    p_eval, p_boxes = _eval_boxes(props, p_rows, True)
    g_in, p_in = class_range_mask(g_eval, CVPR_2019_CLASS_RANGE), class_range_mask(p_eval, CVPR_2019_CLASS_RANGE)
    g_eval, g_boxes, g_rows = g_eval.select(g_in), g_boxes[g_in], g_rows[g_in]
    p_eval, p_boxes = p_eval.select(p_in), p_boxes[p_in]
    index = SampleIndex.build(g_eval, p_eval, sample_order=frames)
    matched, iou = np.zeros(len(g_eval), dtype=bool), np.zeros(len(g_eval))
    for c in unseen:
        m = match(g_eval, p_eval, c, (2.0,), center_distance, index=index)
        hit = m.gt_rows[0] >= 0
        pred, gt_row = m.pred_rows[hit], m.gt_rows[0][hit]
        matched[gt_row] = True
        if pred.size:
            iou[gt_row] = iou_3d_paired(p_boxes[pred], g_boxes[gt_row])
    vel = np.stack([gt.column(c).to_numpy(zero_copy_only=False) for c in ("vx", "vy")], axis=1)[g_rows]
    return np.hypot(vel[:, 0], vel[:, 1]), matched, iou


def row(sweeps: int, gt: pa.Table, props: pa.Table, split, frames: list[str], seconds: float) -> dict:
    """The table row of one ``sweeps`` value."""
    from labelfactory.eval.constants import CVPR_2019_CLASS_RANGE
    from labelfactory.report import proposal_report

    report = proposal_report(gt, props, split, frames=frames, class_range=dict(CVPR_2019_CLASS_RANGE))
    speed, matched, iou = matched_iou(gt, props, tuple(split.unseen), frames)
    out = {"sweeps": sweeps, "ap": report.groups["unseen"].ap, "proposals": report.groups["unseen"].num_proposals,
           "s_per_frame": seconds / len(frames), "num_gt": {}}
    for name, mask in (("all", np.ones(speed.size, bool)), ("static", speed < MOVING_SPEED),
                       ("moving", speed >= MOVING_SPEED)):
        n = int(mask.sum())
        out["num_gt"][name] = n
        out[f"recall_{name}"] = float(matched[mask].mean()) if n else float("nan")
        out[f"iou_{name}"] = float(iou[mask].mean()) if n else float("nan")
    out["unknown_speed"] = int(np.isnan(speed).sum())
    return out


def table(rows: list[dict], stage: str) -> str:
    lines = [f"| {stage}.sweeps | AP | R@2m all / static / moving | mean 3D IoU all / static / moving | proposals | s/frame |",
             "| ---: | ---: | --- | --- | ---: | ---: |"]
    for r in rows:
        rec = " / ".join(f"{r[f'recall_{g}']:.3f}" for g in ("all", "static", "moving"))
        iou = " / ".join(f"{r[f'iou_{g}']:.3f}" for g in ("all", "static", "moving"))
        lines.append(f"| {r['sweeps']} | {r['ap']:.3f} | {rec} | {iou} | {r['proposals']} | {r['s_per_frame']:.3f} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_synthetic_args(parser, frames=72, scenes=4, width=400, height=225)
    parser.add_argument("--split", default="novel4")
    parser.add_argument("--stage", choices=("gbs", "discovery"), default="gbs", help="the lifting stage measured")
    parser.add_argument("--sweeps", default="1,3,10", help="comma-separated <stage>.sweeps values")
    parser.add_argument("--shard-size", type=int, default=18)
    parser.add_argument("--out", type=Path, default=Path("runs/sweeps"))
    add_smoke_arg(parser)
    args = parser.parse_args()
    args.sweeps = sorted({int(s) for s in args.sweeps.split(",") if s.strip()})
    if not args.sweeps or args.sweeps[0] < 1:
        parser.error("--sweeps takes positive counts, e.g. 1,3,10")
    if not args.smoke:
        args.out = args.out.resolve()
        return report(args)
    args.frames, args.scenes, args.width, args.height, args.sweeps = 3, 1, 160, 90, [1, 2]
    with tempfile.TemporaryDirectory(prefix="bench-sweeps-") as tmp:
        args.out = Path(tmp)
        return report(args)


def report(args: argparse.Namespace) -> int:
    """Run the stage once per ``args.sweeps`` value and print the table."""
    from labelfactory.classes import get_split
    from labelfactory.data.rows import gt_table

    split = get_split(args.split)
    rows = []
    for k in args.sweeps:
        frames_tbl, props, seconds = run_stage(args, k)
        frames = frames_tbl.column("frame_id").to_pylist()
        rows.append(row(k, gt_table(frames_tbl), props, split, frames, seconds))
    n = rows[0]["num_gt"]
    print(f"synthetic {args.split}, {len(frames)} frames in {args.scenes} scenes (seed {args.seed}, "
          f"{args.width}x{args.height}, lidar_sweeps), dataset.sweeps = {max(args.sweeps)}; unseen GT scored: "
          f"{n['all']} ({n['static']} static, {n['moving']} moving >= {MOVING_SPEED} m/s, "
          f"{rows[0]['unknown_speed']} without velocity)")
    print()
    print(table(rows, args.stage))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
