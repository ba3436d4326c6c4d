"""Every stage at nuScenes size: s/frame, peak RSS, bytes/frame, the learned models' rates, a
profile of teacher training, and the sharded stages on local dask workers vs serially.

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
* **dask**: the throughput of the sharded (source, map, scene) stages on ``--workers`` local dask
  workers. One ``LocalCluster`` is started for the whole comparison and every worker imports the
  modules the serial stage runs loaded (torch, every stage module, their lazy imports) before the
  first stage; its start-up and warm-up are reported on their own line, outside every row. Then, stage by stage, the stage is recomputed
  (``force``) serially and on that warm cluster (the runner connects to its scheduler as
  ``run.scheduler`` does), back to back so both see the same load: s/frame of each and the
  speed-up. Fit stages are one task each and are not compared. Fixed costs per stage (planning,
  one model load per shard) amortise over ``--frames``/``--shard-size``: ask for hundreds of
  frames and shards of tens (the ``--frames 200 --shard-size 25`` of ``docs/scaling.md``).

``--in-process`` runs the stages in this process (no per-stage RSS: the run's peak so far).

Times depend on the machine and its load: the header prints the load average; compare rows of
one run only.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python bench/scale.py [--frames 12] [--scenes 2] [--width 1600
--height 900] [--workers 2] [--no-models]`` (``make bench-scale``); ``--smoke``: tiny sizes (2 dask
workers still, so the comparison's code runs in CI).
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


def _config(data: str, run_dir: str, workers: int, shard_size: int, train_steps: int, scheduler: str = ""):
    from labelfactory.config import load_config
    from labelfactory.stages import all_stages

    sets = [f'run.dir="{run_dir}"', f"run.shard_size={shard_size}", f"run.workers={workers}", 'dataset.kind="nuscenes"',
            f'dataset.root="{data}"', 'dataset.version="v1.0-synthetic"', f'run.scheduler="{scheduler}"']
    sets += [f"{n}.train.steps={train_steps}" for n, s in all_stages().items() if s.kind == "fit" and train_steps]
    return load_config(None, sets)


# ------------------------------------------------------------------------------------ children
def child(data: str, run_dir: str, stage: str, workers: int, shard_size: int, train_steps: int, force: bool,
          scheduler: str = "") -> None:
    """Run one stage (its inputs exist) in this process, serially or on the dask scheduler at
    ``scheduler``; print one JSON line (``scheduler``: the address its tasks went to, "" serially;
    ``modules``: every module this process has loaded, what a worker imports to be as warm)."""
    from io import StringIO

    from rich.console import Console

    from labelfactory.runtime.runner import Runner

    runner = Runner(_config(data, run_dir, workers, shard_size, train_steps, scheduler), console=Console(file=StringIO()))
    imports_kib = peak_rss_kib()  # every stage module (torch included) imported
    try:
        address = getattr(runner._executor(), "address", "")  # connecting stays outside the timed region
        (result,) = runner.run(only=[stage], force=[stage] if force else None)
    finally:
        runner.close()
    print(json.dumps({"seconds": result.seconds, "computed": result.computed, "imports_kib": imports_kib,
                      "peak_kib": peak_rss_kib(), "scheduler": address,
                      "modules": sorted(m for m in sys.modules if not m.startswith(("__", "bench_")))}), flush=True)


def run_stage(args, data: Path, run_dir: Path, stage: str, workers: int, force: bool, scheduler: str = "") -> dict:
    """One stage's report: from a fresh process (its own peak RSS), or with ``--in-process`` from
    this one (peak RSS so far). ``scheduler``: run its tasks on that dask scheduler's workers."""
    if args.in_process:
        from contextlib import redirect_stdout
        from io import StringIO

        out = StringIO()
        with redirect_stdout(out):
            child(str(data), str(run_dir), stage, workers, args.shard_size, args.train_steps, force, scheduler)
        return json.loads(out.getvalue().strip().splitlines()[-1])
    cmd = [sys.executable, __file__, "--child", str(data), str(run_dir), stage, str(workers), str(args.shard_size),
           str(args.train_steps), str(int(force)), scheduler]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if proc.returncode != 0:
        raise SystemExit(f"stage {stage} failed (exit {proc.returncode})")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------ dask
def warm_worker(modules: list[str]) -> tuple[float, list[str]]:
    """On a dask worker: import ``modules`` (what the serial stage runs loaded: torch, every stage
    module, their lazy imports); ``(seconds, the names that could not be imported)``."""
    import importlib

    t0 = time.perf_counter()
    failed = []
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001 - e.g. a module only another's import can create: reported
            failed.append(name)
    return time.perf_counter() - t0, failed


def dask_comparison(args, data: Path, run_dir: Path, stages: dict, modules: list[str]) -> tuple[dict, dict, dict]:
    """Every sharded stage recomputed serially, then on one warm cluster of ``args.workers`` local
    workers, back to back: ``(serial, parallel, cluster)`` with the stage reports of
    :func:`run_stage` and ``cluster`` = ``{"start_s", "warm_s", "imports_s", "modules", "failed"}``
    (cluster and client up; every worker importing ``modules``, wall; the slowest worker's imports;
    how many modules; the names some worker could not import)."""
    from labelfactory.runtime.executor import DaskExecutor

    t0 = time.perf_counter()
    cluster = DaskExecutor(workers=args.workers)
    start_s = time.perf_counter() - t0
    serial, parallel = {}, {}
    try:
        t0 = time.perf_counter()
        imports = cluster.client.run(warm_worker, modules)
        timing = {"start_s": start_s, "warm_s": time.perf_counter() - t0, "imports_s": max(t for t, _ in imports.values()),
                  "modules": len(modules), "failed": sorted({n for _, f in imports.values() for n in f})}
        if len(imports) != args.workers:
            raise SystemExit(f"the local cluster has {len(imports)} worker(s), not {args.workers}")
        for name, stage in stages.items():
            if stage.kind == "fit":
                continue
            serial[name] = run_stage(args, data, run_dir, name, 1, force=True)
            parallel[name] = run_stage(args, data, run_dir, name, args.workers, force=True, scheduler=cluster.address)
            if parallel[name]["scheduler"] != cluster.address:
                raise SystemExit(f"stage {name} ran on {parallel[name]['scheduler'] or 'no cluster'}, "
                                 f"not on the warm cluster {cluster.address}")
            print(f"[{name}] serial {serial[name]['seconds']:.1f} s, {args.workers} workers "
                  f"{parallel[name]['seconds']:.1f} s", file=sys.stderr, flush=True)
    finally:
        cluster.close()
    return serial, parallel, timing


def print_dask_table(serial: dict, parallel: dict, timing: dict, stages: dict, args) -> None:
    n, w = args.frames, args.workers
    print(f"\nsharded stages on one warm local dask cluster of {w} workers (1 thread each) vs serially, each "
          f"stage recomputed both ways back to back; {n} frames, shard size {args.shard_size}\n")
    print(f"cluster start-up (not in the rows): LocalCluster + client {timing['start_s']:.1f} s, warm-up (every "
          f"worker imports the {timing['modules']} modules the serial stage runs loaded, torch and the stages among "
          f"them) {timing['warm_s']:.1f} s wall, slowest worker {timing['imports_s']:.1f} s; "
          f"{len(timing['failed'])} would not import{': ' if timing['failed'] else ''}{', '.join(timing['failed'][:8])}\n")
    print(f"| stage | kind | tasks | s/frame, serial | s/frame, {w} dask workers | speed-up |")
    print("|---|---|---:|---:|---:|---:|")
    for name, p in parallel.items():
        s = serial[name]
        print(f"| {name} | {stages[name].kind} | {p['computed']} | {s['seconds'] / n:.3f} | {p['seconds'] / n:.3f} | "
              f"{s['seconds'] / p['seconds']:.2f}x |")
    s, p = sum(r["seconds"] for r in serial.values()), sum(r["seconds"] for r in parallel.values())
    print(f"| **all of them** | | | {s / n:.3f} | {p / n:.3f} | {s / p:.2f}x |")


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
        data, run_dir, stage, workers, shard, steps, force, scheduler = sys.argv[2:10]
        child(data, run_dir, stage, int(workers), int(shard), int(steps), bool(int(force)), scheduler)
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_synthetic_args(ap, frames=12, scenes=2, width=1600, height=900)
    ap.add_argument("--shard-size", type=int, default=3)
    ap.add_argument("--train-steps", type=int, default=0, help="cap fit stages' train.steps (0: stage defaults)")
    ap.add_argument("--workers", type=int, default=2, help="local dask workers of the sharded-stage comparison (0, 1: skip)")
    ap.add_argument("--batch", type=int, default=2, help="frames per training step of the model rows")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile-steps", type=int, default=3)
    ap.add_argument("--profile-rows", type=int, default=15)
    ap.add_argument("--in-process", action="store_true", help="stages in this process (peak RSS: the run's so far)")
    ap.add_argument("--no-models", action="store_true", help="skip the model rows and the teacher profile")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny sizes, in process, 2 dask workers: the script runs end to end (CI), no timing worth reading")
    args = ap.parse_args()
    if args.smoke:
        args.frames, args.scenes, args.width, args.height, args.shard_size, args.train_steps = 4, 1, 160, 90, 2, 1
        args.batch, args.repeat, args.profile_steps, args.profile_rows = 1, 1, 1, 5
        args.in_process, args.workers = True, 2
    # the serial rows are this machine's, and the comparison starts its own cluster
    os.environ.pop("DASK_SCHEDULER_ADDRESS", None)

    from labelfactory.data.synthetic import generate
    from labelfactory.stages import all_stages

    stages = all_stages()
    with tempfile.TemporaryDirectory(prefix="lf-scale-") as tmp:
        data, run_dir = Path(tmp) / "data", Path(tmp) / "run"
        t0 = time.perf_counter()
        generate(data, frames=args.frames, scenes=args.scenes, seed=args.seed, width=args.width, height=args.height)
        gen = (time.perf_counter() - t0) / args.frames
        points = sample_points(data)
        serial = {}
        for name, stage in stages.items():
            serial[name] = run_stage(args, data, run_dir, name, 1, force=False)
            serial[name]["bytes"] = stage_bytes(run_dir, name, stage.kind)
            print(f"[{name}] {serial[name]['seconds']:.1f} s, peak {_mib(serial[name]['peak_kib']):.0f} MiB",
                  file=sys.stderr, flush=True)
        modules = sorted(set().union(*(r.pop("modules") for r in serial.values())))
        dask = dask_comparison(args, data, run_dir, stages, modules) if args.workers > 1 else None
        model = [] if args.no_models else model_rows(data, args)
        table = "" if args.no_models else profile_teacher(data, args)
        sensor = dir_bytes(data) / args.frames

    n = args.frames
    load = os.getloadavg()
    print(f"\nlabelfactory at nuScenes size: {n} synthetic frames ({args.scenes} scenes), 6 cameras {args.width}x"
          f"{args.height}, {points:,.0f} LiDAR returns/frame; {os.cpu_count()} CPU(s), OMP_NUM_THREADS="
          f"{os.environ['OMP_NUM_THREADS']}, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} at the end; "
          f"shard size {args.shard_size}; fit stages {args.train_steps or 'at their default'} steps\n")
    print(f"synthetic generator: {gen:.2f} s/frame; sensor files {sensor / 1e6:.2f} MB/frame\n")
    print("| stage | kind | s/frame (serial) | peak RSS MiB (after imports) | bytes/frame on disk |")
    print("|---|---|---:|---:|---:|")
    for name, r in serial.items():
        kind = stages[name].kind
        cells = [name, kind, f"{r['seconds'] / n:.3f}" if kind != "fit" else f"{r['seconds']:.1f} s (one task)",
                 f"{_mib(r['peak_kib']):.0f} ({_mib(r['imports_kib']):.0f})",
                 f"{r['bytes']:,} (artifact)" if kind == "fit" else f"{r['bytes'] / n:,.0f}"]
        print("| " + " | ".join(cells) + " |")
    if dask is not None:
        print_dask_table(*dask, stages, args)
    if args.no_models:
        return
    print("\n| model (stage size) | train samples/s (batch building included) | inference frames/s (forward + decoding) |")
    print("|---|---:|---:|")
    for kind, train, infer in model:
        print(f"| {kind} | {train:.2f} | {infer:.2f} |")
    print(f"\nteacher training profile, {args.profile_steps} step(s) of {args.batch} frame(s), top by self CPU time:\n")
    print(table)


if __name__ == "__main__":
    main()
