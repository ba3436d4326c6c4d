"""Peak memory vs dataset size: streaming means the peak RSS of a run does not grow with its frames.

For each ``--frames`` count a synthetic dataset is generated, then the pipeline up to ``--until``
(default ``fuse`` when registered, else ``gbs``; only the stages that target needs) runs serially
in a **fresh** Python process. The parent reads that child's own peak RSS from ``os.wait4``
(the per-child form of ``getrusage(RUSAGE_CHILDREN)``); the child also reports its peak after
each stage, so a stage that holds the dataset shows where the peak moves. Verdict: the largest
run's peak within 20 % of the smallest's.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python bench/memory.py [--frames 100 1000] [--until fuse]
[--train-steps 20] [--shard-size 8] [--width 200 --height 112]``. 1,000 frames take minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from labelfactory.data.synthetic.cli_args import add_smoke_arg

os.environ.setdefault("OMP_NUM_THREADS", "1")
TOLERANCE = 0.20


def _mib(kib: float) -> float:
    return kib / 1024.0  # ru_maxrss is in KiB on Linux


# ------------------------------------------------------------------------------------ child
def child(data: str, run_dir: str, until: str, train_steps: int, shard_size: int) -> None:
    """Run the stages ``until`` needs, serially, in this process; print one JSON line."""
    from io import StringIO

    from rich.console import Console

    from labelfactory.config import load_config
    from labelfactory.runtime.runner import Runner
    from labelfactory.stages import all_stages

    start_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    registered = all_stages()
    need, order = {until}, []
    for name in reversed(list(registered)):
        if name in need:
            order.append(name)
            need |= set(registered[name].inputs) | ({"ingest"} if registered[name].kind == "map" else set())
    stages = {n: registered[n] for n in reversed(order)}
    sets = [f'run.dir="{run_dir}"', f"run.shard_size={shard_size}", "run.workers=1", 'dataset.kind="nuscenes"',
            f'dataset.root="{data}"', 'dataset.version="v1.0-synthetic"']
    sets += [f"{n}.train.steps={train_steps}" for n, s in stages.items() if s.kind == "fit" and train_steps]
    runner = Runner(load_config(None, sets), stages=stages, console=Console(file=StringIO()))
    report = {"imports_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "start_kib": start_rss, "stages": []}
    try:
        for name in stages:  # one stage per call, so the peak is read after each
            t0 = time.perf_counter()
            runner.run(only=[name])
            report["stages"].append([name, time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss])
    finally:
        runner.close()
    print(json.dumps(report), flush=True)


# ------------------------------------------------------------------------------------ parent
def measure(data: Path, run_dir: Path, args) -> dict:
    cmd = [sys.executable, __file__, "--child", str(data), str(run_dir), args.until, str(args.train_steps),
           str(args.shard_size)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"child run failed (exit {proc.returncode})")
    report = json.loads(out.strip().splitlines()[-1])
    report["peak_kib"] = usage.ru_maxrss
    return report


def default_until() -> str:
    from labelfactory.stages import all_stages

    stages = all_stages()
    return "fuse" if "fuse" in stages else "gbs"


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        data, run_dir, until, steps, shard = sys.argv[2:7]
        child(data, run_dir, until, int(steps), int(shard))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--until", default=None, help="last stage (default: fuse if registered, else gbs)")
    ap.add_argument("--train-steps", type=int, default=20, help="cap fit stages' train.steps (0: stage defaults)")
    ap.add_argument("--shard-size", type=int, default=8)
    ap.add_argument("--frames-per-scene", type=int, default=40)
    ap.add_argument("--width", type=int, default=200)
    ap.add_argument("--height", type=int, default=112)
    ap.add_argument("--seed", type=int, default=0)
    add_smoke_arg(ap)
    args = ap.parse_args()
    if args.smoke:
        args.frames, args.until, args.train_steps, args.shard_size = [2, 4], args.until or "gbs", 1, 2
        args.frames_per_scene, args.width, args.height = 2, 96, 54
    args.until = args.until or default_until()

    from labelfactory.data.synthetic import generate

    reports = {}
    with tempfile.TemporaryDirectory(prefix="lf-memory-") as tmp:
        for n in args.frames:
            data = Path(tmp) / f"data{n}"
            t0 = time.perf_counter()
            generate(data, frames=n, scenes=max(1, n // args.frames_per_scene), seed=args.seed, width=args.width,
                     height=args.height)
            gen = time.perf_counter() - t0
            reports[n] = measure(data, Path(tmp) / f"run{n}", args)
            reports[n]["generate_s"] = gen
            print(f"[{n} frames] generated in {gen:.0f} s, pipeline peak RSS {_mib(reports[n]['peak_kib']):.0f} MiB",
                  file=sys.stderr, flush=True)

    stages = [s for s, *_ in reports[args.frames[0]]["stages"]]
    print(f"\nPeak RSS of a serial run up to {args.until} (fresh process per size; shard size {args.shard_size}, "
          f"fit stages capped at {args.train_steps or 'default'} steps, {args.width}x{args.height} images)\n")
    head = " | ".join(f"{n} frames: s, peak MiB" for n in args.frames)
    print(f"| stage | {head} |")
    print("|---|" + "---:|" * len(args.frames))
    print("| (imports) | " + " | ".join(f"-, {_mib(reports[n]['imports_kib']):.0f}" for n in args.frames) + " |")
    for i, stage in enumerate(stages):
        cells = []
        for n in args.frames:
            _, secs, kib = reports[n]["stages"][i]
            cells.append(f"{secs:.1f}, {_mib(kib):.0f}")
        print(f"| {stage} | " + " | ".join(cells) + " |")
    print("| **process peak (wait4)** | " + " | ".join(f"**{_mib(reports[n]['peak_kib']):.0f}**" for n in args.frames) + " |")
    lo, hi = reports[min(args.frames)]["peak_kib"], reports[max(args.frames)]["peak_kib"]
    growth = hi / lo - 1.0
    verdict = "flat (within 20 %)" if growth <= TOLERANCE else "NOT flat"
    print(f"\n{max(args.frames)} vs {min(args.frames)} frames: peak RSS {growth:+.1%} -> {verdict}")


if __name__ == "__main__":
    main()
