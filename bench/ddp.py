"""Data-parallel training (``ranks``): samples/s of one process vs ``R`` DDP ranks on the CPU (gloo).

Frames: the synthetic generator at ``--width`` x ``--height`` (6 cameras, a 32-beam sweep), each
with its GT boxes as global targets and as local queries (``bench/teacher_profile.py``'s items).
The model is the teacher stage's (``TeacherStageConfig().model``) or, with ``--model student``,
the student stage's, under ``--threads`` intra-op threads per process. Both runs train on the same
``--steps x --batch`` samples: one process ``steps`` steps of ``batch`` frames, ``R`` ranks
``steps / R`` steps of ``R x batch`` frames (:func:`~labelfactory.models.distributed.rank_schedule`),
alternating, ``--repeats`` runs each.

Prints per run kind (medians): samples/s over the whole call (the ranks' start-up included: spawn,
imports, the model sent to each rank), samples/s of the steady steps (rank 0's step clock from the
second step on, no start-up), CPU seconds per sample of all the processes (the parent's, or the
ranks'; the ranks' start-up included), and rank 0's own CPU seconds per sample it trains in the
steady steps (``time.process_time``: the cost of a sample in one rank, the all-reduce included,
whatever the load). On a loaded machine the steady rate's ratio also counts the larger share of
the cores that more processes get; ``R x`` the last column's ratio (one process / a rank) is the
speed-up where every rank has a core of its own and nothing else runs (printed as "on idle cores").

Run: ``.venv/bin/python bench/ddp.py [--ranks 2] [--frames 8] [--steps 8] [--batch 2]
[--width 1600 --height 900] [--threads 1] [--repeats 2] [--model teacher|student]``; ``--smoke``: tiny sizes.
"""

from __future__ import annotations

import argparse
import functools
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("OMP_NUM_THREADS", "1")


def build(item, spec):
    """The training sample of a ``teacher_items`` item (module-level: the ranks unpickle it)."""
    from labelfactory.models import make_sample

    frame, boxes, names, local = item
    return make_sample(frame, spec, boxes, names, local=local)


class StepClock:
    """``on_step`` that appends each step's wall clock and its process's CPU clock to a file: rank 0 calls it."""

    def __init__(self, path: Path):
        self.path = path

    def __call__(self, step: int, parts) -> None:
        with open(self.path, "a") as fh:
            fh.write(f"{step} {time.time()} {time.process_time()}\n")

    def steady(self) -> tuple[int, float, float]:
        """(steps after the first, wall seconds and CPU seconds of the calling process they took)."""
        rows = [[float(v) for v in line.split()[1:]] for line in self.path.read_text().splitlines()]
        if len(rows) < 2:
            raise SystemExit(f"{self.path}: {len(rows)} step(s) logged; a steady rate needs two: raise --steps")
        return len(rows) - 1, rows[-1][0] - rows[0][0], rows[-1][1] - rows[0][1]


def _cpu_seconds() -> float:
    """CPU seconds of this process and of its finished children (the ranks)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def timed_run(items, cfg, spec, batch: int, steps: int, ranks: int, tmp: Path, run: int) -> dict[str, float]:
    """One training of ``steps x batch`` samples over ``ranks`` processes: its rates and CPU per sample."""
    from labelfactory.models import TrainConfig, build_model, train
    from labelfactory.models.distributed import rank_schedule
    from labelfactory.models.schedule import FrameBatches

    batches = FrameBatches(items, functools.partial(build, spec=spec), batch, seed=0)
    loop = rank_schedule(TrainConfig(steps=steps, warmup_steps=1, lr=1e-3), ranks)
    clock = StepClock(tmp / f"clock-{ranks}-{run}.txt")
    samples = loop.steps * ranks * batches.per_batch  # every rank trains loop.steps batches
    model = build_model(cfg, 0)
    t0, c0 = time.perf_counter(), _cpu_seconds()
    train(model, batches, loop, ranks=ranks, on_step=clock)
    wall, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    steady_steps, steady_s, steady_cpu = clock.steady()
    return {"wall": samples / wall, "steady": steady_steps * ranks * batches.per_batch / steady_s, "cpu": cpu / samples,
            "rank_cpu": steady_cpu / (steady_steps * batches.per_batch)}


def main() -> None:
    from labelfactory.data.synthetic.cli_args import add_smoke_arg, add_synthetic_args

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_synthetic_args(ap, frames=8, scenes=1, width=1600, height=900)
    ap.add_argument("--ranks", type=int, default=2, help="DDP ranks compared with one process")
    ap.add_argument("--model", choices=("teacher", "student"), default="teacher", help="the stage whose model trains")
    ap.add_argument("--batch", type=int, default=2, help="frames per step and rank (the stage's frames_per_batch)")
    ap.add_argument("--steps", type=int, default=8, help="one-process steps (the ranks run steps / ranks)")
    ap.add_argument("--threads", type=int, default=1, help="intra-op torch threads per process (the stage's threads)")
    ap.add_argument("--repeats", type=int, default=2, help="alternating runs of each kind")
    add_smoke_arg(ap)
    args = ap.parse_args()
    if args.smoke:
        args.frames, args.width, args.height, args.batch, args.steps, args.repeats = 4, 160, 90, 1, 4, 1

    import torch

    from labelfactory.data.synthetic import generate
    from labelfactory.models import InputSpec
    from labelfactory.models.threads import torch_threads
    from labelfactory.stages import all_stages
    from teacher_profile import teacher_items

    cfg = all_stages()[args.model].config_type().model
    spec = InputSpec.for_teacher(cfg) if args.model == "teacher" else InputSpec.for_student(cfg)
    runs: dict[int, list[dict[str, float]]] = {1: [], args.ranks: []}
    with tempfile.TemporaryDirectory(prefix="lf-ddp-") as tmp:
        data = generate(Path(tmp) / "data", frames=args.frames, scenes=args.scenes, seed=args.seed,
                        width=args.width, height=args.height)
        items = teacher_items(data, max(args.frames, args.batch * args.ranks))
        if args.model == "student":
            items = [(frame, boxes, names, None) for frame, boxes, names, _ in items]
        load_before = os.getloadavg()[0]
        with torch_threads(args.threads):
            for run in range(args.repeats):
                for ranks in runs:
                    runs[ranks].append(timed_run(items, cfg, spec, args.batch, args.steps, ranks, Path(tmp), run))
    print(f"{args.model} training at the stage's model size, {args.steps} x {args.batch} samples per run, 6 cameras "
          f"{args.width}x{args.height}; torch {torch.__version__}, {args.threads} thread(s) per process, "
          f"{os.cpu_count()} cores, load average {load_before:.1f} before / {os.getloadavg()[0]:.1f} after\n")
    print("| processes | samples/s, whole call | samples/s, steady steps | CPU s / sample, all processes, whole call "
          "| rank 0's CPU s per sample it trains, steady steps |")
    print("|---|---:|---:|---:|---:|")
    med = {r: {k: statistics.median(run[k] for run in runs[r]) for k in runs[1][0]} for r in runs}
    for ranks, m in med.items():
        name = "1 (ranks = 1)" if ranks == 1 else f"{ranks} DDP ranks (gloo)"
        print(f"| {name} | {m['wall']:.2f} | {m['steady']:.2f} | {m['cpu']:.2f} | {m['rank_cpu']:.3f} |")
    one, many = med[1], med[args.ranks]
    pairs = ", ".join(f"{a:.2f}/{b:.2f}" for a, b in zip((r["steady"] for r in runs[1]), (r["steady"] for r in runs[args.ranks])))
    print(f"\n{args.ranks} ranks / 1 process: {many['wall'] / one['wall']:.2f}x whole call, "
          f"{many['steady'] / one['steady']:.2f}x steady, CPU per sample {many['cpu'] / one['cpu']:.2f}x "
          f"(steady, per rank: {many['rank_cpu'] / one['rank_cpu']:.2f}x; on idle cores "
          f"{args.ranks * one['rank_cpu'] / many['rank_cpu']:.2f}x) "
          f"(medians of {args.repeats}; steady samples/s per run, 1 / {args.ranks}: {pairs})")


if __name__ == "__main__":
    main()
