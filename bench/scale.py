"""Every stage at nuScenes size: s/frame, peak RSS, bytes/frame, the learned models' rates, a
profile of teacher training, and the map stages on 2 local dask workers vs 1.

Frames: the synthetic generator at nuScenes' sensor size (6 cameras of ``--width`` x ``--height``,
default 1600 x 900; a 32-beam sweep of about 34k returns). Rows:

* **stages**: the whole DAG, serially, one **fresh** process per stage (its peak RSS, ``VmHWM``,
  imports included; its peak after imports is printed too), s/frame of the
  stage (``StageResult.seconds``: planning, shard I/O and the stage's work), the bytes/frame
  its shards (or artifact) take on disk;
* **models**: one AdamW step of the teacher and the student at the stages' model size on
  ``--batch`` frames (batch building from the frame files included: the fit stages build every
  batch so) -> train samples/s, and one frame's forward + decoding -> inference frames/s
  (``bench/models.py``'s ``bench``), on the CPU;
* **profile**: ``torch.profiler`` over ``--profile-steps`` teacher training steps (batch
  building in a ``batch`` record), the top entries by self CPU time;
* **dask**: each map stage recomputed (``force``) on ``--workers`` local dask workers, next to
  its serial time (fit stages always run in the driver).

``--in-process`` runs the stages in this process (no per-stage RSS: the run's peak so far).

Times depend on the machine and its load: the header prints the load average; compare rows of
one run only.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python bench/scale.py [--frames 12] [--scenes 2] [--width 1600
--height 900] [--workers 2]`` (``make bench-scale``); ``--smoke``: tiny sizes.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from labelfactory.data.synthetic.cli_args import add_synthetic_args

os.environ.setdefault("OMP_NUM_THREADS", "1")
BENCH = Path(__file__).resolve().parent


def _mib(kib: float) -> float:
    return kib / 1024.0


def peak_rss_kib() -> int:
    """This process's peak RSS in KiB: ``VmHWM`` (reset by ``exec``, unlike ``ru_maxrss``, which a
    child inherits from the parent it was forked from), ``ru_maxrss`` where there is no /proc."""
    try:
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) for line in status if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _config(data: str, run_dir: str, workers: int, shard_size: int, train_steps: int):
    from labelfactory.config import load_config
    from labelfactory.stages import all_stages

    sets = [f'run.dir="{run_dir}"', f"run.shard_size={shard_size}", f"run.workers={workers}", 'dataset.kind="nuscenes"',
            f'dataset.root="{data}"', 'dataset.version="v1.0-synthetic"']
    sets += [f"{n}.train.steps={train_steps}" for n, s in all_stages().items() if s.kind == "fit" and train_steps]
    return load_config(None, sets)


# ------------------------------------------------------------------------------------ children
def child(data: str, run_dir: str, stage: str, workers: int, shard_size: int, train_steps: int, force: bool) -> None:
    """Run one stage (its inputs exist) in this process; print one JSON line."""
    from io import StringIO

    from rich.console import Console

    from labelfactory.runtime.runner import Runner

    runner = Runner(_config(data, run_dir, workers, shard_size, train_steps), console=Console(file=StringIO()))
    imports_kib = peak_rss_kib()  # every stage module (torch included) imported
    try:
        runner._executor()  # a LocalCluster starts outside the timed region
        (result,) = runner.run(only=[stage], force=[stage] if force else None)
    finally:
        runner.close()
    print(json.dumps({"seconds": result.seconds, "computed": result.computed, "imports_kib": imports_kib,
                      "peak_kib": peak_rss_kib()}), flush=True)


def run_stage(args, data: Path, run_dir: Path, stage: str, workers: int, force: bool) -> dict:
    """One stage's report: from a fresh process (its own peak RSS), or with ``--in-process`` from
    this one (peak RSS so far)."""
    if args.in_process:
        from contextlib import redirect_stdout
        from io import StringIO

        out = StringIO()
        with redirect_stdout(out):
            child(str(data), str(run_dir), stage, workers, args.shard_size, args.train_steps, force)
        return json.loads(out.getvalue().strip().splitlines()[-1])
    cmd = [sys.executable, __file__, "--child", str(data), str(run_dir), stage, str(workers), str(args.shard_size),
           str(args.train_steps), str(int(force))]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if proc.returncode != 0:
        raise SystemExit(f"stage {stage} failed (exit {proc.returncode})")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------ pieces
def bench_module(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else 0


def stage_bytes(run_dir: Path, name: str, kind: str) -> int:
    from labelfactory.store.run import RunStore

    store = RunStore(run_dir)
    return dir_bytes(store.artifact_dir(name)) if kind == "fit" else dir_bytes(run_dir / name)


def sample_points(data: Path) -> float:
    from labelfactory.data.adapters import DatasetConfig, make_adapter

    adapter = make_adapter(DatasetConfig(kind="nuscenes", root=str(data), version="v1.0-synthetic"))
    ids = adapter.list_frames()[:3]
    return sum(adapter.load(f).points().shape[0] for f in ids) / len(ids)


def model_rows(data: Path, args) -> list[tuple[str, float, float]]:
    """(model, train samples/s, inference frames/s) at the stages' model sizes."""
    import torch

    from labelfactory.data.adapters import DatasetConfig, make_adapter
    from labelfactory.stages import all_stages

    models = bench_module("models")
    torch.set_num_threads(1)
    adapter = make_adapter(DatasetConfig(kind="nuscenes", root=str(data), version="v1.0-synthetic"))
    frames = [adapter.load(f) for f in adapter.list_frames()[: max(args.batch, 1)]]
    rows = []
    for kind, make in (("teacher", models.teacher_batch), ("student", models.student_batch)):
        cfg = all_stages()[kind].config_type().model
        r = models.bench(cfg, make, frames, args.batch, args.repeat)
        rows.append((kind, args.batch / r["step"], 1.0 / r["infer"]))
    return rows


def profile_teacher(data: Path, args) -> str:
    """The top entries by self CPU time of ``--profile-steps`` teacher training steps."""
    import torch
    from torch.profiler import ProfilerActivity, profile, record_function

    from labelfactory.data.adapters import DatasetConfig, make_adapter
    from labelfactory.models import build_model
    from labelfactory.stages import all_stages

    models = bench_module("models")
    torch.set_num_threads(1)
    adapter = make_adapter(DatasetConfig(kind="nuscenes", root=str(data), version="v1.0-synthetic"))
    frames = [adapter.load(f) for f in adapter.list_frames()[: max(args.batch, 1)]]
    cfg = all_stages()["teacher"].config_type().model
    model = build_model(cfg, 0)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)

    def step():
        with record_function("batch"):
            batch = models.teacher_batch(cfg, frames[: args.batch])
        with record_function("forward+loss"):
            loss, _ = model.training_loss(batch)
        optimizer.zero_grad()
        with record_function("backward"):
            loss.backward()
        with record_function("optimizer"):
            optimizer.step()

    step()  # warm-up
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(args.profile_steps):
            step()
    averages = prof.key_averages()
    phases = {e.key: e.cpu_time_total for e in averages if e.key in ("batch", "forward+loss", "backward", "optimizer")}
    total = sum(phases.values()) or 1.0
    head = "phases (CPU total per step): " + ", ".join(
        f"{k} {v / 1e3 / args.profile_steps:.0f} ms ({v / total:.0%})" for k, v in phases.items()) + "\n\n"
    return head + averages.table(sort_by="self_cpu_time_total", row_limit=args.profile_rows)


# ------------------------------------------------------------------------------------ main
def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        data, run_dir, stage, workers, shard, steps, force = sys.argv[2:9]
        child(data, run_dir, stage, int(workers), int(shard), int(steps), bool(int(force)))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_synthetic_args(ap, frames=12, scenes=2, width=1600, height=900)
    ap.add_argument("--shard-size", type=int, default=3)
    ap.add_argument("--train-steps", type=int, default=0, help="cap fit stages' train.steps (0: stage defaults)")
    ap.add_argument("--workers", type=int, default=2, help="local dask workers of the map-stage comparison (0: skip)")
    ap.add_argument("--batch", type=int, default=2, help="frames per training step of the model rows")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile-steps", type=int, default=3)
    ap.add_argument("--profile-rows", type=int, default=15)
    ap.add_argument("--in-process", action="store_true", help="stages in this process (peak RSS: the run's so far)")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny sizes, in process, no dask: the script runs end to end (CI), no timing worth reading")
    args = ap.parse_args()
    if args.smoke:
        args.frames, args.scenes, args.width, args.height, args.shard_size, args.train_steps = 4, 1, 160, 90, 2, 1
        args.batch, args.repeat, args.profile_steps, args.profile_rows = 1, 1, 1, 5
        args.in_process, args.workers = True, 0

    from labelfactory.data.synthetic import generate
    from labelfactory.stages import all_stages

    stages = all_stages()
    with tempfile.TemporaryDirectory(prefix="lf-scale-") as tmp:
        data, run_dir = Path(tmp) / "data", Path(tmp) / "run"
        t0 = time.perf_counter()
        generate(data, frames=args.frames, scenes=args.scenes, seed=args.seed, width=args.width, height=args.height)
        gen = (time.perf_counter() - t0) / args.frames
        points = sample_points(data)
        serial, parallel = {}, {}
        for name, stage in stages.items():
            serial[name] = run_stage(args, data, run_dir, name, 1, force=False)
            serial[name]["bytes"] = stage_bytes(run_dir, name, stage.kind)
            print(f"[{name}] {serial[name]['seconds']:.1f} s, peak {_mib(serial[name]['peak_kib']):.0f} MiB",
                  file=sys.stderr, flush=True)
        if args.workers > 1:
            for name, stage in stages.items():
                if stage.kind != "fit":
                    parallel[name] = run_stage(args, data, run_dir, name, args.workers, force=True)
        model = model_rows(data, args)
        table = profile_teacher(data, args)
        sensor = dir_bytes(data) / args.frames

    n = args.frames
    load = os.getloadavg()
    print(f"\nlabelfactory at nuScenes size: {n} synthetic frames ({args.scenes} scenes), 6 cameras {args.width}x"
          f"{args.height}, {points:,.0f} LiDAR returns/frame; {os.cpu_count()} CPU(s), OMP_NUM_THREADS="
          f"{os.environ['OMP_NUM_THREADS']}, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} at the end; "
          f"shard size {args.shard_size}; fit stages {args.train_steps or 'at their default'} steps\n")
    print(f"synthetic generator: {gen:.2f} s/frame; sensor files {sensor / 1e6:.2f} MB/frame\n")
    print("| stage | kind | s/frame (serial) | peak RSS MiB (after imports) | bytes/frame on disk |"
          + (f" s/frame, {args.workers} dask workers | speed-up |" if parallel else ""))
    print("|---|---|---:|---:|---:|" + ("---:|---:|" if parallel else ""))
    for name, r in serial.items():
        kind = stages[name].kind
        cells = [name, kind, f"{r['seconds'] / n:.3f}" if kind != "fit" else f"{r['seconds']:.1f} s (one task)",
                 f"{_mib(r['peak_kib']):.0f} ({_mib(r['imports_kib']):.0f})",
                 f"{r['bytes']:,} (artifact)" if kind == "fit" else f"{r['bytes'] / n:,.0f}"]
        if parallel:
            p = parallel.get(name)
            cells += ["", ""] if p is None else [f"{p['seconds'] / n:.3f}", f"{r['seconds'] / p['seconds']:.2f}x"]
        print("| " + " | ".join(cells) + " |")
    maps = [k for k in parallel]
    if maps:
        s, p = sum(serial[k]["seconds"] for k in maps), sum(parallel[k]["seconds"] for k in maps)
        print(f"| **map stages** | map | {s / n:.3f} | | | {p / n:.3f} | {s / p:.2f}x |")
    print("\n| model (stage size) | train samples/s (batch building included) | inference frames/s (forward + decoding) |")
    print("|---|---:|---:|")
    for kind, train, infer in model:
        print(f"| {kind} | {train:.2f} | {infer:.2f} |")
    print(f"\nteacher training profile, {args.profile_steps} step(s) of {args.batch} frame(s), top by self CPU time:\n")
    print(table)


if __name__ == "__main__":
    main()
