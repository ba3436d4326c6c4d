"""Where each map stage's time goes at nuScenes size: s/frame and the top profile entries.

Frames: the synthetic generator at nuScenes' sensor size (6 cameras of ``--width`` x ``--height``,
default 1600 x 900; a 32-beam sweep), ``--frames`` of them in one shard (``--shard-size``, default
all of them, so a stage's one-off ``setup``, e.g. a model load, is paid once; its share is printed
apart). The whole DAG runs once in this process (the fit stages capped at ``--train-steps``: their
models are trained too briefly to be any good, so the learned stages' outputs differ from a real
run's, their cost per frame does not depend on the weights). Then every source and map stage is
recomputed (``force``) serially in this process three times:

* unprofiled: s/frame (``StageResult.seconds``: planning, shard I/O, ``setup`` and ``run_frame``);
* under ``cProfile``: the shares of ``setup`` and ``run_frame`` in the stage, and the top
  ``--rows`` functions by self time and by cumulative time (the runtime's own wrappers, which
  contain everything, left out of the cumulative table), each as ``function | file:line | share``
  of the stage's profiled time;
* under ``torch.profiler`` (CPU): the top ``--rows`` torch ops by self CPU time, printed for the
  stages that run any (refine, teacher_heatmaps, predict).

Profilers slow what they measure (cProfile more so for many small Python calls): read the
shares, and the unprofiled s/frame for time. Times depend on the machine and its load: the
header prints the load average.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python bench/map_profile.py [--frames 6] [--width 1600 --height
900] [--rows 8] [--stages gbs,refine]``; ``--smoke``: tiny sizes (CI).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import tempfile
from io import StringIO
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))

from scale import _config  # noqa: E402 - bench/scale.py: the synthetic run's config

from labelfactory.data.synthetic.cli_args import add_smoke_arg, add_synthetic_args  # noqa: E402

#: cProfile entries that contain the whole stage (the runner, its executor and tasks, the profiler):
#: left out of the cumulative table, where they would fill the top rows at ~100 %.
WRAPPER_FILES = (os.path.join("labelfactory", "runtime", ""), "cProfile", "contextlib", "threading", __file__)
#: built-ins that wrap the whole stage the same way (the executor's generator, the profiler's call).
WRAPPER_BUILTINS = ("<built-in method builtins.exec>", "<built-in method builtins.next>")


def _where(key: tuple[str, int, str]) -> str:
    """``file:line`` of a pstats key, the path from the package root (or the last two parts)."""
    file, line, _ = key
    if file == "~":
        return "(built-in)"
    parts = Path(file).parts
    for root in ("labelfactory", "stages", "torch", "numpy", "pyarrow", "scipy", "PIL", "bench"):
        if root in parts:
            return f"{'/'.join(parts[len(parts) - parts[::-1].index(root) - 1:])}:{line}"
    return f"{'/'.join(parts[-2:])}:{line}"


def _name(key: tuple[str, int, str]) -> str:
    return key[2].replace("|", "/")


def _code_key(fn) -> tuple[str, int, str] | None:
    code = getattr(fn, "__code__", None)
    return (code.co_filename, code.co_firstlineno, code.co_name) if code else None


def _table(rows: list[tuple[str, str, float]]) -> str:
    lines = ["| function | file:line | share |", "|---|---|---:|"]
    lines += [f"| `{name}` | {where} | {share:.1%} |" for name, where, share in rows]
    return "\n".join(lines)


def cprofile_report(stats: pstats.Stats, stage, rows: int) -> tuple[float, str]:
    """(profiled seconds, the Markdown report) of one stage's cProfile statistics."""
    entries = stats.stats  # key -> (primitive calls, calls, self s, cumulative s, callers)
    total = max(ct for _, _, _, ct, _ in entries.values()) or 1.0
    parts = []
    for label, fn in (("setup", stage.setup), ("run_frame", stage.run_frame)):
        key = _code_key(fn)
        if key in entries:
            parts.append(f"`{label}` {entries[key][3] / total:.1%}")
    by_self = sorted(entries.items(), key=lambda kv: -kv[1][2])[:rows]
    nested = [(k, v) for k, v in entries.items()
              if not any(w in k[0] for w in WRAPPER_FILES) and k[2] not in WRAPPER_BUILTINS]
    by_cum = sorted(nested, key=lambda kv: -kv[1][3])[:rows]
    text = (f"of the stage's profiled {total:.2f} s: {', '.join(parts) or 'no setup/run_frame entry'} "
            f"(the rest: planning, shard reads and writes)\n\nby self time:\n\n"
            f"{_table([(_name(k), _where(k), v[2] / total) for k, v in by_self])}\n\n"
            f"by cumulative time:\n\n{_table([(_name(k), _where(k), v[3] / total) for k, v in by_cum])}")
    return total, text


def torch_report(run, rows: int) -> str:
    """The top torch ops by self CPU time of ``run()``, "" when it ran none."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run()
    ops = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    if not ops:
        return ""
    total = sum(e.self_cpu_time_total for e in prof.key_averages()) or 1.0
    top = sorted(ops, key=lambda e: -e.self_cpu_time_total)[:rows]
    lines = ["| torch op | calls | self CPU ms | share of torch self CPU |", "|---|---:|---:|---:|"]
    lines += [f"| `{e.key}` | {e.count} | {e.self_cpu_time_total / 1e3:.1f} | {e.self_cpu_time_total / total:.1%} |"
              for e in top]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_synthetic_args(ap, frames=6, scenes=1, width=1600, height=900)
    add_smoke_arg(ap)
    ap.add_argument("--shard-size", type=int, default=0, help="frames per shard (0: all in one)")
    ap.add_argument("--train-steps", type=int, default=2, help="cap of the fit stages' train.steps")
    ap.add_argument("--rows", type=int, default=8, help="entries per profile table")
    ap.add_argument("--stages", default="", help="comma-separated stages to profile (default: every source/map stage)")
    args = ap.parse_args()
    if args.smoke:
        args.frames, args.scenes, args.width, args.height, args.train_steps, args.rows = 2, 1, 160, 90, 1, 4
    os.environ.pop("DASK_SCHEDULER_ADDRESS", None)  # serial, in this process

    import torch
    from rich.console import Console

    from labelfactory.data.synthetic import generate
    from labelfactory.runtime.runner import Runner
    from labelfactory.stages import all_stages

    torch.set_num_threads(1)
    stages = all_stages()
    chosen = [s for s in args.stages.split(",") if s] or [n for n, s in stages.items() if s.kind in ("source", "map")]
    unknown = sorted(set(chosen) - set(stages))
    if unknown:
        raise SystemExit(f"--stages: no stage {', '.join(unknown)}; the stages are {', '.join(stages)}")
    n = args.frames
    with tempfile.TemporaryDirectory(prefix="lf-map-profile-") as tmp:
        data, run_dir = Path(tmp) / "data", Path(tmp) / "run"
        generate(data, frames=n, scenes=args.scenes, seed=args.seed, width=args.width, height=args.height)
        cfg = _config(str(data), str(run_dir), 1, args.shard_size or n, args.train_steps)
        runner = Runner(cfg, console=Console(file=StringIO()))
        try:
            runner.run()  # every input exists
            reports = []
            for name in chosen:
                def once(stage_name=name):
                    (result,) = runner.run(only=[stage_name], force=[stage_name])
                    return result
                seconds = once().seconds
                profiler = cProfile.Profile()
                profiler.runcall(once)
                total, text = cprofile_report(pstats.Stats(profiler), stages[name], args.rows)
                reports.append((name, seconds, total, text, torch_report(once, args.rows)))
                print(f"[{name}] {seconds / n:.3f} s/frame", file=sys.stderr, flush=True)
        finally:
            runner.close()

    load = os.getloadavg()
    print(f"map stages at nuScenes size: {n} synthetic frames, 6 cameras {args.width}x{args.height}, one shard of "
          f"{args.shard_size or n}, serial in one process; {os.cpu_count()} CPU(s), OMP_NUM_THREADS="
          f"{os.environ['OMP_NUM_THREADS']}, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} at the end\n")
    print("| stage | s/frame (unprofiled) | s/frame (under cProfile) |")
    print("|---|---:|---:|")
    for name, seconds, total, _, _ in reports:
        print(f"| {name} | {seconds / n:.3f} | {total / n:.3f} |")
    for name, seconds, _, text, torch_text in reports:
        print(f"\n### {name}: {seconds / n:.3f} s/frame\n\n{text}")
        if torch_text:
            print(f"\ntorch ops (torch.profiler):\n\n{torch_text}")


if __name__ == "__main__":
    main()
