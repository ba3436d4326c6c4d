"""What ``labelfactory run`` says when it ends: finished (where the pool is, its rows by source
and class, the rows stages dropped, failures, the next commands) or interrupted (what was kept,
how to resume). :func:`dropped_lines` is also what ``labelfactory status`` prints about drops."""

from __future__ import annotations

import json

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from labelfactory.progress import duration
from labelfactory.runtime.tasks import DROPPED_META
from labelfactory.store.run import RunStore

#: Label stages, most final first: the first one a run holds is "the pool" the summary describes.
POOL_STAGES = ("track", "fuse")


def _config_arg(config_path) -> str:
    return f" -c {config_path}" if config_path else ""


def finished(runner, seconds: float, config_path=None) -> list[str]:
    store: RunStore = runner.store
    lines = [f"run finished in {duration(seconds)}: {store.root}"]
    for r in runner.results:
        lines.append(f"  {r.stage:<17} {r.computed} computed, {r.reused} reused" + (f", {r.failed_frames} frame(s) skipped" if r.failed_frames else ""))
    pool = next((s for s in POOL_STAGES if s in runner.stages and store.has_output(s)), None)
    if pool is not None:
        tbl = store.read_table(pool, columns=["class_name", "source"])
        by_source = {k: v for k, v in zip(*_counts(tbl, "source"))}
        by_class = {k: v for k, v in zip(*_counts(tbl, "class_name"))}
        lines.append(f"  pool: {store.stage_dir(pool)}  {tbl.num_rows} labels")
        lines.append("    by source: " + ", ".join(f"{k} {v}" for k, v in by_source.items()))
        lines.append("    by class:  " + ", ".join(f"{k} {v}" for k, v in by_class.items()))
    lines += ["  " + line for line in dropped_lines(store, runner.stages)]
    failed = sum(store.failed_frames(n) for n in runner.stages)
    lines.append(f"  failures: {failed} frame(s), see {store.failures_path}" if failed else "  failures: none")
    c = _config_arg(config_path)
    nxt = [f"labelfactory status{c}"]
    if pool is not None:
        nxt += [f"labelfactory report pool{c}", f"labelfactory viz{c} --stage {pool}",
                f"labelfactory export{c} --stage {pool} --format kitti"]
    if "predict" in runner.stages and store.has_output("predict"):
        nxt.append(f"labelfactory eval{c} --stage predict")
    lines.append("  next: " + " | ".join(nxt))
    return lines


def interrupted(runner, signal_name: str, config_path=None) -> list[str]:
    store: RunStore = runner.store
    stage = runner.current_stage or "?"
    kept = []
    if stage in runner.stages and runner.stages[stage].kind != "fit":
        kept.append(f"{store.finished_shards(stage)} finished shard(s) of {stage}")
    for name, st in runner.stages.items():
        step = store.latest_checkpoint_step(name) if st.kind == "fit" else None
        if step is not None and (name == stage or not store.has_output(name)):
            kept.append(f"the {name} checkpoint at step {step}")
    what = ", ".join(kept) if kept else "every finished shard"
    return [f"interrupted ({signal_name}) during {stage}: kept {what} and everything before it",
            f"resume with: labelfactory run{_config_arg(config_path)}"]


def dropped(store: RunStore, stage: str) -> dict[str, dict[str, int]]:
    """``{reason: {class: n}}`` the stage dropped, summed over the ``labelfactory.dropped``
    metadata of its shards (empty when it counted nothing or has no shards). A missing or damaged
    shard adds nothing: ``status`` shows it stale and the next run recomputes it with its counts."""
    total: dict[str, dict[str, int]] = {}
    for shard in store.records(stage):
        path = store.shard_path(stage, shard)
        try:
            raw = (pq.read_schema(path).metadata or {}).get(DROPPED_META.encode())
            counts = json.loads(raw) if raw else {}
        except (OSError, pa.ArrowException, ValueError):
            continue
        for reason, per_class in counts.items():
            into = total.setdefault(reason, {})
            for cls, n in per_class.items():
                into[cls] = into.get(cls, 0) + int(n)
    return total


def dropped_lines(store: RunStore, stages) -> list[str]:
    """One line per stage that dropped rows: ``detect2d: dropped 12 (score<0.1: car 8, bus 1; nms:
    car 3)``, reasons by count, classes by count within a reason."""
    lines = []
    for stage in stages:
        counts = dropped(store, stage)
        if not counts:
            continue
        by_reason = sorted(counts.items(), key=lambda kv: (-sum(kv[1].values()), kv[0]))
        parts = ["{}: {}".format(reason, ", ".join(f"{c} {n}" for c, n in sorted(per.items(), key=lambda kv: (-kv[1], kv[0]))))
                 for reason, per in by_reason]
        lines.append(f"{stage}: dropped {sum(sum(p.values()) for p in counts.values())} ({'; '.join(parts)})")
    return lines


def _counts(tbl, column: str) -> tuple[list, list]:
    vc = pc.value_counts(tbl[column]).to_pylist() if tbl.num_rows else []
    vc.sort(key=lambda d: -d["counts"])
    return [d["values"] for d in vc], [d["counts"] for d in vc]
