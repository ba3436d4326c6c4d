"""Benchmark: training-step and inference time of the teacher and the student on CPU.

Frames come from a small synthetic dataset (written to a temp folder: 6 cameras at 400 x 225,
a 32-beam sweep, ~20 boxes per frame), so image decoding and point loading are included, as in
the stages. Rows: the ``tiny`` test models, the 2-core budget models the stages use by default
(the model configs' defaults, ``TeacherConfig()`` / ``StudentConfig()``) and the ``large()`` presets. ``step``: one AdamW step on a batch of ``--batch`` frames (median over
``--repeat`` steps after one warm-up step); ``infer``: one frame's forward pass + decoding.
Times depend on the machine and its load; compare rows of one run only.

Run: ``OMP_NUM_THREADS=1 python bench/models.py [--batch 2] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.data.synthetic import generate
from labelfactory.models import (
    InputSpec, StudentConfig, TeacherConfig, build_model, collate, detect, make_local_queries, make_sample, predict,
)


def teacher_batch(cfg: TeacherConfig, frames):
    spec = InputSpec.for_teacher(cfg)
    samples = []
    for f in frames:
        names = list(f.gt.classes)
        local = make_local_queries(f.gt.boxes, names, f.gt.boxes, names)  # GT as GBS boxes: realistic query counts
        samples.append(make_sample(f, spec, f.gt.boxes, names, local=local))
    return collate(samples)


def student_batch(cfg: StudentConfig, frames):
    spec = InputSpec.for_student(cfg)
    return collate([make_sample(f, spec, f.gt.boxes, list(f.gt.classes)) for f in frames])


def bench(cfg, make_batch, frames, batch: int, repeat: int) -> dict:
    model = build_model(cfg, 0)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    times = []
    for _ in range(repeat + 1):
        t0 = time.perf_counter()
        loss, _ = model.training_loss(make_batch(cfg, frames[:batch]))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - t0)
    model.eval()
    t0 = time.perf_counter()
    one = make_batch(cfg, frames[:1])
    predict(model, one) if model.kind == "teacher" else detect(model, one)
    infer = time.perf_counter() - t0
    return {"params_m": sum(p.numel() for p in model.parameters()) / 1e6, "step": statistics.median(times[1:]), "infer": infer}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--smoke", action="store_true", help="tiny sizes: the script runs end to end (CI), no timing worth reading")
    args = parser.parse_args()
    if args.smoke:
        args.batch, args.repeat = 1, 1
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        size = (160, 90) if args.smoke else (400, 225)
        root = generate(Path(tmp) / "data", frames=max(args.batch, 2), scenes=1, seed=0, width=size[0], height=size[1])
        adapter = make_adapter(DatasetConfig(kind="nuscenes", root=str(root), version="v1.0-synthetic"))
        frames = [adapter.load(f) for f in adapter.list_frames()]
        rows = [
            ("teacher", "tiny", TeacherConfig.tiny(lidar=True), teacher_batch),
            ("teacher", "budget (stage default)", TeacherConfig(), teacher_batch),
            ("teacher", "large", TeacherConfig.large(), teacher_batch),
            ("student", "tiny", StudentConfig.tiny(), student_batch),
            ("student", "budget (stage default)", StudentConfig(), student_batch),
            ("student", "large", StudentConfig.large(), student_batch),
        ]
        if args.smoke:
            rows = [r for r in rows if r[1] == "tiny"]
        print(f"| model | size | BEV | params (M) | train step, {args.batch} frames (s) | inference, 1 frame (s) |")
        print("|---|---|---|---:|---:|---:|")
        for kind, size, cfg, make in rows:
            r = bench(cfg, make, frames, args.batch, args.repeat)
            grid = f"{cfg.grid.height}x{cfg.grid.width} @ {cfg.grid.cell:g} m"
            print(f"| {kind} | {size} | {grid} | {r['params_m']:.2f} | {r['step']:.2f} | {r['infer']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
