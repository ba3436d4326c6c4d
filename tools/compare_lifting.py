"""Compare the lifting stages on the same synthetic frames: GBS ``fnp`` vs GBS ``default`` vs
``discovery``, scored by the proposal-quality report (``labelfactory.report.proposal_report``).

One run directory per method under ``--out``, all on the same generated dataset and the same 2D
detections: the first run executes ``ingest`` and ``detect2d`` (simulated detector, default
noise), the others get those two stage directories as hard links (``cp -al``; the runner
reuses them: same config sections, same fingerprints) and run only their own stage. Scoring is
that of ``labelfactory report proposals`` (devkit matching, the CVPR 2019 class ranges, GT
without LiDAR points dropped), per group of the split:

* ``mAP``: nuScenes mean AP over the 0.5 / 1 / 2 / 4 m centre-distance thresholds, then over
  the group's classes; ``AP@2m`` the 2 m threshold alone;
* ``R@2m``: recall at 2 m over all proposals (no score cut); ``ATE``: mean centre error of the
  2 m matches (m); ``yaw``: mean heading error of the matches (rad, 2 pi period), ``yaw|pi``
  the same modulo pi.

Prints a Markdown table and writes it to ``<out>/compare.md`` (plus ``compare.json``).

    OMP_NUM_THREADS=1 .venv/bin/python tools/compare_lifting.py --frames 200 --out runs/lifting
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from labelfactory.data.synthetic.cli_args import add_synthetic_args

os.environ.setdefault("OMP_NUM_THREADS", "1")

METHODS = ("fnp", "default", "discovery")
SHARED = ("ingest", "detect2d")


def overrides(args: argparse.Namespace, run_dir: Path, method: str) -> list[str]:
    """``--set`` style overrides of the run of ``method`` (dataset, split, detector, preset)."""
    synth = (f"{{frames = {args.frames}, scenes = {args.scenes}, seed = {args.seed}, "
             f"width = {args.width}, height = {args.height}}}")
    out = [
        f'run.name="lifting-{method}"', f'run.dir="{run_dir}"', f"run.shard_size={args.shard_size}",
        'dataset.kind="synthetic"', f'dataset.root="{args.out / "data"}"', f"dataset.synth={synth}",
        f'classes.split="{args.split}"', 'detect2d.backend="simulated"',
    ]
    if method in ("fnp", "default"):
        out.append(f'gbs.preset="{method}"')
    return out


def stage_of(method: str) -> str:
    return "discovery" if method == "discovery" else "gbs"


def link_shared(source: Path, target: Path) -> None:
    """Share the upstream stage directories of the run ``source`` with the run ``target`` (hard links)."""
    from labelfactory.store.run import RunStore

    for stage in SHARED:
        RunStore(target).share_stage(RunStore(source), stage)


def run_method(args: argparse.Namespace, method: str, first: Path | None) -> tuple[Path, float]:
    """Run ``method``'s stage (and, for the first run, its upstream); returns the run directory
    and the stage's wall time (s; 0 when every shard was reused)."""
    from labelfactory.config import load_config
    from labelfactory.runtime.runner import Runner
    from labelfactory.stages import all_stages

    run_dir = args.out / method
    if first is not None and not (run_dir / "detect2d").is_dir():
        link_shared(first, run_dir)
    cfg = load_config(None, overrides(args, run_dir, method))
    registered = all_stages()  # only the stages this method needs
    runner = Runner(cfg, stages={name: registered[name] for name in (*SHARED, stage_of(method))})
    try:
        results = runner.run(until=stage_of(method), force=[stage_of(method)] if args.force else None)
    finally:
        runner.close()
    mine = [r for r in results if r.stage == stage_of(method)]
    computed = sum(r.computed for r in mine)
    return run_dir, sum(r.seconds for r in mine) if computed else 0.0


def score(args: argparse.Namespace, run_dir: Path, method: str):
    """The proposal report of ``method``'s stage in ``run_dir``."""
    from labelfactory.classes import get_split
    from labelfactory.data.rows import gt_table
    from labelfactory.eval.constants import CVPR_2019_CLASS_RANGE
    from labelfactory.report import proposal_report
    from labelfactory.report.run import detector_name
    from labelfactory.store.run import RunStore

    store = RunStore(run_dir)
    frames = store.read_table("ingest")
    proposals = store.read_table(stage_of(method))
    return proposal_report(gt_table(frames), proposals, get_split(args.split),
                           frames=frames.column("frame_id").to_pylist(),
                           class_range=dict(CVPR_2019_CLASS_RANGE), detector=detector_name(run_dir))


def fmt(v: float, digits: int = 3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def table(rows: list[dict]) -> str:
    """Markdown table of the per-group metrics."""
    head = ("| method | group | classes | GT | proposals | mAP | AP@2m | R@2m | ATE (m) | yaw (rad) | yaw\\|pi (rad) "
            "| s/frame |")
    lines = [head, "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['group']} | {', '.join(r['classes'])} | {r['num_gt']} "
                     f"| {r['num_proposals']} | {fmt(r['map'])} | {fmt(r['ap_2m'])} | {fmt(r['recall_2m'])} | {fmt(r['ate'], 2)} "
                     f"| {fmt(r['yaw'], 2)} | {fmt(r['yaw_pi'], 2)} | {fmt(r['seconds_per_frame'], 3)} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_synthetic_args(parser, frames=200, scenes=10, width=400, height=225, seed=3)
    parser.add_argument("--split", default="novel4")
    parser.add_argument("--shard-size", type=int, default=20)
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of fnp,default,discovery")
    parser.add_argument("--out", type=Path, default=Path("runs/lifting"))
    parser.add_argument("--force", action="store_true", help="recompute the lifting stages (to time them)")
    args = parser.parse_args()
    args.out = args.out.resolve()
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        parser.error(f"unknown methods {unknown}; use some of {', '.join(METHODS)}")

    rows, first = [], None
    for method in methods:
        start = time.perf_counter()
        run_dir, seconds = run_method(args, method, first)
        first = first or run_dir
        report = score(args, run_dir, method)
        per_frame = seconds / report.num_frames if seconds > 0 else math.nan
        print(f"{method}: {report.num_proposals} proposals on {report.num_frames} frames "
              f"({time.perf_counter() - start:.0f} s incl. upstream)", file=sys.stderr)
        for group in ("seen", "unseen"):
            g = report.groups[group]
            rows.append({"method": method, "group": group, "classes": g.classes, "num_gt": g.num_gt,
                         "num_proposals": g.num_proposals, "map": g.ap, "ap_2m": g.ap_center.get("2"),
                         "recall_2m": g.recall, "ate": g.trans_err, "yaw": g.yaw_err, "yaw_pi": g.yaw_err_pi,
                         "seconds_per_frame": per_frame})
    text = table(rows)
    header = (f"Synthetic {args.split}: {args.frames} frames, {args.scenes} scenes, seed {args.seed}, "
              f"{args.width}x{args.height}; 2D detections SIMULATED (projected GT + noise, default knobs). "
              f"s/frame: the stage's wall time per frame in this run (one worker; n/a: reused from an "
              f"earlier run).")
    print(header)
    print()
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "compare.md").write_text(header + "\n\n" + text + "\n")
    (args.out / "compare.json").write_text(json.dumps(rows, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
