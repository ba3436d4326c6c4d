"""Profile teacher training at nuScenes image size: where a step's CPU time goes, op by op.

Frames: the synthetic generator at nuScenes' sensor size (6 cameras of ``--width`` x ``--height``,
default 1600 x 900, a 32-beam sweep), each with its GT boxes as global targets and as local
queries (realistic query counts). The model is the teacher stage's (``TeacherStageConfig().model``)
under ``--threads`` intra-op threads (1, the stage's default ``teacher.threads``). A training
step is the stage's: the batch built from the frame files (``FrameBatches``: image decoding,
resizing and normalisation, points), the forward pass and loss, backward and AdamW, each in a
``torch.profiler`` record (``batch``, ``forward+loss``, ``backward``, ``optimizer``).

Prints: the phases' share of a step, the top ``--rows`` entries by self CPU time (by op, and by
op and input shapes, ``record_shapes``) and samples/s over ``--steps`` profiled steps (after one
warm-up step). ``--loader-workers W``: also the training loop itself (``train``, ``--steps`` steps
per run) with the batches built in-process and by ``W`` DataLoader workers
(:mod:`labelfactory.models.loader`), alternating, ``--repeats`` runs each: samples/s and their
ratio, whether both gave the same weights, and the training process's own CPU seconds per sample
(``time.process_time``; the loader's workers are other processes), whose ratio is the speed-up
where the workers have cores of their own, whatever the load. The profiler slows the profiled steps (more so
with ``record_shapes``): their samples/s is below the loop's.

Times depend on the machine and its load: read the shares, and compare rates of one run only
(``bench/scale.py`` has the stage-by-stage table).

Run: ``OMP_NUM_THREADS=1 .venv/bin/python bench/teacher_profile.py [--frames 4] [--steps 6]
[--width 1600 --height 900] [--threads 1] [--loader-workers 1 --repeats 3]``; ``--smoke``: tiny sizes.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

PHASES = ("batch", "forward+loss", "backward", "optimizer")


def teacher_items(data: Path, count: int):
    """``count`` frames of the dataset at ``data`` with GT as targets and as local queries."""
    from labelfactory.data.adapters import DatasetConfig, make_adapter
    from labelfactory.models import make_local_queries

    adapter = make_adapter(DatasetConfig(kind="nuscenes", root=str(data), version="v1.0-synthetic"))
    items = []
    for fid in adapter.list_frames()[:count]:
        frame = adapter.load(fid)
        names = [*map(str, frame.gt.classes)]
        items.append((frame, frame.gt.boxes, names, make_local_queries(frame.gt.boxes, names, frame.gt.boxes, names)))
    return items


def profile_training(items, cfg, batch: int, steps: int, rows: int) -> tuple[str, float]:
    """(the profile's report, samples/s of the profiled steps) of ``steps`` training steps."""
    import torch
    from torch.profiler import ProfilerActivity, profile, record_function

    from labelfactory.models import InputSpec, build_model, make_sample
    from labelfactory.models.schedule import FrameBatches
    from labelfactory.models.train import deterministic

    spec = InputSpec.for_teacher(cfg)
    batches = FrameBatches(items, lambda it: make_sample(it[0], spec, it[1], it[2], local=it[3]), batch, seed=0)
    model = build_model(cfg, 0)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)

    def step(i: int) -> None:
        with record_function("batch"):
            b = batches(i)
        with record_function("forward+loss"):
            loss, _ = model.training_loss(b, i)
        optimizer.zero_grad(set_to_none=True)
        with record_function("backward"):
            loss.backward()
        with record_function("optimizer"):
            optimizer.step()

    with deterministic():  # as in train()
        step(0)  # warm-up
        t0 = time.perf_counter()
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            for i in range(1, steps + 1):
                step(i)
        rate = steps * batches.per_batch / (time.perf_counter() - t0)
    by_op = prof.key_averages()
    phases = {e.key: e.cpu_time_total for e in by_op if e.key in PHASES}
    total = sum(phases.values()) or 1.0
    head = "phases (CPU total per step): " + ", ".join(
        f"{k} {phases[k] / 1e3 / steps:.0f} ms ({phases[k] / total:.0%})" for k in PHASES if k in phases)
    ops = by_op.table(sort_by="self_cpu_time_total", row_limit=rows, max_name_column_width=40)
    shapes = prof.key_averages(group_by_input_shape=True).table(
        sort_by="self_cpu_time_total", row_limit=rows, max_name_column_width=40, max_shapes_column_width=60)
    return f"{head}\n\nby op:\n{ops}\nby op and input shapes:\n{shapes}", rate


def loader_ratio(items, cfg, batch: int, steps: int, workers: int, repeats: int) -> str:
    """Samples/s of ``train`` with in-process batches vs ``workers`` loader workers, alternating runs."""
    import statistics

    import torch

    from labelfactory.models import InputSpec, TrainConfig, build_model, make_sample, train
    from labelfactory.models.schedule import FrameBatches

    spec = InputSpec.for_teacher(cfg)
    loop = TrainConfig(steps=steps, warmup_steps=1, lr=1e-3)
    rates: dict[int, list[float]] = {0: [], workers: []}
    cpu: dict[int, list[float]] = {0: [], workers: []}  # the training process's CPU seconds per sample
    weights: dict[int, list[torch.Tensor]] = {}
    for _ in range(repeats):
        for w in (0, workers):
            batches = FrameBatches(items, lambda it: make_sample(it[0], spec, it[1], it[2], local=it[3]), batch, seed=0)
            model = build_model(cfg, 0)
            t0, c0 = time.perf_counter(), time.process_time()
            train(model, batches, loop, loader_workers=w)
            rates[w].append(steps * batches.per_batch / (time.perf_counter() - t0))
            cpu[w].append((time.process_time() - c0) / (steps * batches.per_batch))
            weights[w] = [v.clone() for v in model.state_dict().values()]
    same = all(torch.equal(a, b) for a, b in zip(weights[0], weights[workers]))
    r0, rw = statistics.median(rates[0]), statistics.median(rates[workers])
    c0, cw = statistics.median(cpu[0]), statistics.median(cpu[workers])
    return (f"train(), {steps} steps x {repeats} alternating runs: in-process batches {r0:.2f} samples/s, "
            f"{workers} loader worker(s) {rw:.2f} samples/s: {rw / r0:.2f}x (medians; runs "
            f"{', '.join(f'{a:.2f}/{b:.2f}' for a, b in zip(rates[0], rates[workers]))}); same weights: {same}\n"
            f"the training process's CPU per sample: {c0:.2f} s in-process, {cw:.2f} s with the loader: {c0 / cw:.2f}x "
            f"(the speed-up where the loader has a core of its own)")


def main() -> None:
    from labelfactory.data.synthetic.cli_args import add_smoke_arg, add_synthetic_args

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_synthetic_args(ap, frames=2, scenes=1, width=1600, height=900)
    ap.add_argument("--batch", type=int, default=2, help="frames per step (the stage's frames_per_batch)")
    ap.add_argument("--steps", type=int, default=3, help="profiled steps (after one warm-up step)")
    ap.add_argument("--rows", type=int, default=20, help="top entries printed")
    ap.add_argument("--threads", type=int, default=1, help="intra-op torch threads (the stage's teacher.threads)")
    ap.add_argument("--loader-workers", type=int, default=0, help="also time train() with this many loader workers")
    ap.add_argument("--repeats", type=int, default=3, help="alternating runs of the loader comparison")
    ap.add_argument("--data", type=Path, default=None, help="an existing synthetic dataset (default: generate one)")
    add_smoke_arg(ap)
    args = ap.parse_args()
    if args.smoke:
        args.frames, args.width, args.height, args.batch, args.steps, args.rows = 2, 160, 90, 1, 1, 5
        args.loader_workers, args.repeats = 1, 1

    import torch

    from labelfactory.data.synthetic import generate
    from labelfactory.models.threads import torch_threads
    from labelfactory.stages import all_stages

    cfg = all_stages()["teacher"].config_type().model
    with tempfile.TemporaryDirectory(prefix="lf-teacher-profile-") as tmp:
        data = args.data
        if data is None:
            data = generate(Path(tmp) / "data", frames=args.frames, scenes=args.scenes, seed=args.seed,
                            width=args.width, height=args.height)
        items = teacher_items(data, max(args.frames, args.batch))
        with torch_threads(args.threads):
            report, rate = profile_training(items, cfg, args.batch, args.steps, args.rows)
            ratio = loader_ratio(items, cfg, args.batch, args.steps, args.loader_workers, args.repeats) \
                if args.loader_workers else ""
    load = os.getloadavg()
    print(f"teacher training at the stage's model size, {args.steps} step(s) of {args.batch} frame(s), 6 cameras "
          f"{args.width}x{args.height} -> {cfg.image_width}x{cfg.image_height}; torch {torch.__version__}, {args.threads} thread(s), "
          f"load average {load[0]:.1f}\n")
    print(f"{rate:.2f} samples/s (under this load; compare rates of one run only)\n")
    print(report)
    if ratio:
        print(ratio)


if __name__ == "__main__":
    main()
