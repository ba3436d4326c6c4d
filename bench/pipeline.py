"""Pipeline throughput in one table: every component's rate, each next to its reference where one exists.

Rows (one run, one machine; compare rows of the same run only):

* synthetic generator frames/s (``bench/synth.py``'s instrumented loop);
* per map stage of an end-to-end serial run (``detect2d`` simulated, ``gbs``, ...): frames/s, and
  detections/s for ``gbs``; fit stages: wall time of the stage;
* GBS FnP vectorised vs the per-candidate loop of the original code, on this run's detections
  (``bench/gbs.py``'s ``fnp_frame``), detections/s;
* class-agnostic BEV NMS vs a shapely-polygon reference on the same boxes (``bench/nms.py``),
  boxes/s, with a check that both keep the same boxes;
* teacher and student training samples/s at the stage models' size (``bench/models.py``: one AdamW
  step on a batch, batch building included);
* nuScenes evaluation time (``bench/eval.py``'s synthetic boxes through ``evaluate``);
* end-to-end frames/s of ``labelfactory run`` over the whole registered DAG with 1 (serial) and 2
  local dask workers (fit stages always run in the driver).

Pieces that are not available yet print ``n/a`` with the reason (e.g. ``stage not registered``).

Run: ``OMP_NUM_THREADS=1 .venv/bin/python bench/pipeline.py [--frames 24] [--scenes 3] [--width 400]
[--height 225] [--workers 1 2] [--train-steps N] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from labelfactory.data.synthetic.cli_args import add_synthetic_args

os.environ.setdefault("OMP_NUM_THREADS", "1")

BENCH = Path(__file__).resolve().parent


@dataclass
class Row:
    component: str
    workload: str
    rate: str  # value with unit, or "n/a (...)"
    reference: str = ""
    ratio: str = ""


def na(component: str, why: str) -> Row:
    return Row(component, "", f"n/a ({why})")


def bench_module(name: str) -> ModuleType:
    """Import ``bench/<name>.py`` (bench/ is not a package)."""
    path = BENCH / f"{name}.py"
    if not path.exists():
        raise ImportError(f"bench/{name}.py not written yet")
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def guarded(component: str, fn, *args) -> list[Row]:
    """Run one measurement; a missing piece or a failure becomes an ``n/a`` row, never a crash."""
    try:
        return fn(*args)
    except ImportError as exc:
        return [na(component, str(exc))]
    except Exception as exc:  # noqa: BLE001 - a benchmark table reports what it could not measure
        traceback.print_exc(limit=3, file=sys.stderr)
        return [na(component, f"failed: {type(exc).__name__}: {exc}"[:120])]


def registered() -> dict:
    from labelfactory.stages import all_stages

    return all_stages()


# ------------------------------------------------------------------------------------ pieces
def generator_rows(args, data: Path) -> list[Row]:
    synth = bench_module("synth")
    r = synth.run(args.frames, args.scenes, args.width, args.height, args.seed, data)
    return [Row("synthetic generator", f"{args.frames} frames, 6 x {args.width}x{args.height} px + LiDAR",
                f"{args.frames / r['total']:.2f} frames/s")]


def run_config(data: Path, run_dir: Path, workers: int, args):
    from labelfactory.config import load_config

    sets = [f'run.dir="{run_dir}"', f"run.shard_size={args.shard_size}", f"run.workers={workers}",
            'dataset.kind="nuscenes"', f'dataset.root="{data}"', 'dataset.version="v1.0-synthetic"']
    if args.train_steps:
        sets += [f"{n}.train.steps={args.train_steps}" for n, s in registered().items() if s.kind == "fit"]
    return load_config(None, sets)


def end_to_end(data: Path, run_dir: Path, workers: int, args) -> tuple[float, dict]:
    """Seconds of a whole-DAG run and its StageResults by stage."""
    from labelfactory.runtime.runner import Runner

    from io import StringIO

    from rich.console import Console

    shutil.rmtree(run_dir, ignore_errors=True)
    runner = Runner(run_config(data, run_dir, workers, args), console=Console(file=StringIO()))
    try:
        runner._executor()  # start the LocalCluster outside the timed region
        t0 = time.perf_counter()
        results = runner.run()
        return time.perf_counter() - t0, {r.stage: r for r in results}
    finally:
        runner.close()


def stage_rows(results: dict, run_dir: Path, frames: int) -> list[Row]:
    import pyarrow.parquet as pq

    stages = registered()
    rows = []
    for name in ("detect2d", "gbs"):
        if name not in stages:
            rows.append(na(f"{name} stage", "stage not registered"))
    for name, r in results.items():
        stage = stages[name]
        if stage.kind == "fit":
            rows.append(Row(f"{name} stage (fit)", f"{frames} frames, serial", f"{r.seconds:.1f} s wall"))
            continue
        label = f"{name} stage" + (" (simulated)" if name == "detect2d" and _simulated(run_dir) else "")
        rows.append(Row(label, f"{frames} frames, serial, shard I/O included", f"{frames / r.seconds:.1f} frames/s"))
        if name == "gbs":
            n = sum(pq.ParquetFile(p).metadata.num_rows for p in (run_dir / "detect2d").glob("part-*.parquet"))
            rows.append(Row("gbs stage (default preset)", f"{n} detections", f"{n / r.seconds:,.0f} detections/s"))
    return rows


def _simulated(run_dir: Path) -> bool:
    import pyarrow.parquet as pq

    part = next((run_dir / "detect2d").glob("part-*.parquet"), None)
    if part is None:
        return False
    return (pq.ParquetFile(part).schema_arrow.metadata or {}).get(b"labelfactory.simulated") == b"true"


def gbs_loop_rows(run_dir: Path, args) -> list[Row]:
    if "gbs" not in registered():
        return [na("gbs FnP vectorised vs loop", "stage not registered")]
    gbs = bench_module("gbs")
    import pyarrow.compute as pc

    from labelfactory.data.rows import frame_from_row
    from labelfactory.lifting import GBSConfig
    from labelfactory.store.run import RunStore

    store = RunStore(run_dir)
    frames = [frame_from_row(r) for r in store.read_table("ingest").to_pylist()[: args.gbs_frames]]
    dets = store.read_table("detect2d")
    cfg = GBSConfig(preset="fnp", nms_2d_iou=1.0)
    work = [(f.points(), f.cameras, dets.filter(pc.equal(dets["frame_id"], f.frame_id))) for f in frames]
    n = sum(d.num_rows for *_, d in work)

    def all_frames(loop: bool) -> int:
        return sum(gbs.fnp_frame(p, c, d, cfg, loop) for p, c, d in work)

    if all_frames(True) != all_frames(False):
        return [na("gbs FnP vectorised vs loop", "loop and vectorised disagree")]
    best = gbs.interleaved_best({"loop": lambda: all_frames(True), "fast": lambda: all_frames(False)},
                                max(args.repeat, 1), slow={"loop"})
    t_loop, t_fast = best["loop"], best["fast"]
    return [Row("gbs FnP search, vectorised", f"{len(frames)} frames, {n} detections", f"{n / t_fast:,.0f} detections/s",
                f"per-candidate loop {n / t_loop:,.0f} detections/s", f"{t_loop / t_fast:.1f}x")]


def nms_rows(args) -> list[Row]:
    nms = bench_module("nms")
    from labelfactory.geometry.nms import nms_bev

    out = []
    for label, n, extent in (("spread", 1000, 100.0), ("crowded", 1000, 12.0)):
        boxes, scores = nms.scene(n, extent)
        t_ours, keep = nms.best_time(lambda: nms_bev(boxes, scores, nms.THRESHOLD), args.repeat)
        t_ref, ref = nms.best_time(lambda: nms.shapely_nms(boxes, scores, nms.THRESHOLD), max(1, args.repeat // 2))
        same = "same kept boxes" if keep.tolist() == ref.tolist() else "KEPT BOXES DIFFER"
        out.append(Row("BEV NMS (IoU > 0.1)", f"{n} boxes, {label}; {same}", f"{n / t_ours:,.0f} boxes/s",
                       f"shapely polygons {n / t_ref:,.0f} boxes/s", f"{t_ref / t_ours:.1f}x"))
    return out


def training_rows(data: Path, args) -> list[Row]:
    stages = registered()
    rows = []
    wanted = [("teacher", "teacher_batch"), ("student", "student_batch")]
    missing = [k for k, _ in wanted if k not in stages]
    rows += [na(f"{k} training", "stage not registered") for k in missing]
    if len(missing) == len(wanted):
        return rows
    models = bench_module("models")
    import torch

    from labelfactory.data.adapters import DatasetConfig, make_adapter

    torch.set_num_threads(1)
    adapter = make_adapter(DatasetConfig(kind="nuscenes", root=str(data), version="v1.0-synthetic"))
    frames = [adapter.load(f) for f in adapter.list_frames()[: args.batch]]
    for kind, make in wanted:
        if kind in missing:
            continue
        cfg = stages[kind].config_type().model  # the stage's model size
        r = models.bench(cfg, getattr(models, make), frames, args.batch, args.repeat)
        rows.append(Row(f"{kind} training (stage model)", f"AdamW steps of {args.batch} frames, batch building included",
                        f"{args.batch / r['step']:.2f} samples/s", f"inference {1 / r['infer']:.2f} frames/s"))
    return rows


def eval_rows(args) -> list[Row]:
    ev = bench_module("eval")
    cfg = ev.DetectionConfig.cvpr_2019()
    gt, pred = ev.synthetic(args.eval_frames, 40, 200)
    t0 = time.perf_counter()
    metrics = ev.evaluate(gt, pred, cfg)
    secs = time.perf_counter() - t0
    return [Row("nuScenes detection eval (mAP/NDS)", f"{args.eval_frames} frames, {len(gt)} GT, {len(pred)} predictions",
                f"{secs:.2f} s ({args.eval_frames / secs:,.0f} frames/s)", f"mAP {metrics.mean_ap:.3f}")]


def e2e_rows(timings: dict[int, float], frames: int) -> list[Row]:
    if not timings:
        return []
    base = timings.get(1)
    return [Row(f"end to end, {'serial' if w == 1 else f'{w} local dask workers'}", f"{frames} frames, whole DAG",
                f"{frames / secs:.2f} frames/s ({secs:.0f} s)", "" if w == 1 or base is None else "serial run",
                "" if w == 1 or base is None else f"{base / secs:.2f}x") for w, secs in sorted(timings.items())]


# ------------------------------------------------------------------------------------ main
def print_table(rows: list[Row], args, stages: list[str]) -> None:
    print(f"\nlabelfactory pipeline benchmark: {args.frames} synthetic frames ({args.scenes} scenes, "
          f"{args.width}x{args.height}), shard size {args.shard_size}, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}, "
          f"{os.cpu_count()} CPU(s)\nregistered stages: {', '.join(stages)}\n")
    print("| component | workload | throughput | reference (same run) | speed-up |")
    print("|---|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r.component} | {r.workload} | {r.rate} | {r.reference} | {r.ratio} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_synthetic_args(ap, frames=24, scenes=3, width=400, height=225)
    ap.add_argument("--shard-size", type=int, default=4)
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2], help="end-to-end runs (1 = serial); none: skip")
    ap.add_argument("--train-steps", type=int, default=0, help="cap fit stages' train.steps (0: stage defaults)")
    ap.add_argument("--gbs-frames", type=int, default=4, help="frames for the FnP loop comparison")
    ap.add_argument("--batch", type=int, default=2, help="frames per training step")
    ap.add_argument("--eval-frames", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: the script runs end to end (CI), no timing worth reading; a failed row fails the script")
    args = ap.parse_args()
    if args.smoke:
        args.frames, args.scenes, args.width, args.height, args.shard_size = 4, 1, 160, 90, 2
        args.workers, args.train_steps, args.gbs_frames, args.batch, args.eval_frames, args.repeat = [1], 1, 1, 1, 20, 1

    stages = list(registered())
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="lf-bench-") as tmp:
        data = Path(tmp) / "data"
        rows += guarded("synthetic generator", generator_rows, args, data)
        if not data.exists():
            from labelfactory.data.synthetic import generate

            generate(data, frames=args.frames, scenes=args.scenes, seed=args.seed, width=args.width, height=args.height)
        timings: dict[int, float] = {}
        first: dict | None = None
        for w in args.workers:
            try:
                secs, results = end_to_end(data, Path(tmp) / f"run{w}", w, args)
            except Exception as exc:  # noqa: BLE001
                traceback.print_exc(limit=3, file=sys.stderr)
                rows.append(na(f"end to end, {w} worker(s)", f"failed: {type(exc).__name__}"))
                continue
            timings[w] = secs
            if first is None:
                first = results
                rows += guarded("stages", stage_rows, results, Path(tmp) / f"run{w}", args.frames)
                rows += guarded("gbs FnP vectorised vs loop", gbs_loop_rows, Path(tmp) / f"run{w}", args)
        if first is None:
            rows.append(na("per-stage rates", "no end-to-end run (see --workers)"))
        rows += guarded("BEV NMS", nms_rows, args)
        rows += guarded("training", training_rows, data, args)
        rows += guarded("nuScenes eval", eval_rows, args)
        rows += e2e_rows(timings, args.frames)
    print_table(rows, args, stages)
    failed = [r.component for r in rows if r.rate.startswith("n/a (failed")]
    if args.smoke and failed:
        raise SystemExit(f"failed rows: {', '.join(failed)}")


if __name__ == "__main__":
    main()
