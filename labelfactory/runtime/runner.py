"""The DAG runner: plan what is missing or stale, run it in dependency order, record everything.

A map shard is reused only when its manifest record holds the expected key (stage version,
canonical config hash, upstream fingerprints, frame list) and the file on disk still has the
recorded sha256 and a footer with the recorded row count; otherwise it is recomputed. Fit stages
follow the same rule for their artifact directory.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import time
import uuid
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from labelfactory.config import canonical_hash, config_to_dict, stage_config_hash, write_config
from labelfactory.errors import LabelFactoryError, PartialRunError, SchemaError, StageError
from labelfactory.runtime.progress import StageProgress
from labelfactory.runtime.stage import Stage
from labelfactory.runtime.tasks import FrameFailed, ShardTask, execute_map_shard
from labelfactory.schemas import FAILURES
from labelfactory.store.atomic import file_sha256, write_bytes_atomic
from labelfactory.store.manifest import ShardKey, ShardRecord, read_record, read_records, write_summary
from labelfactory.store.shards import footer_rows

log = logging.getLogger(__name__)
FIT_SHARD = "artifact"


@dataclass
class ShardPlan:
    shard: str
    frames: list[str]
    key: ShardKey | None  # None when an upstream shard is not fresh yet
    fresh: bool
    reason: str = ""
    upstream_files: dict[str, str] = field(default_factory=dict)
    excluded: list[dict] = field(default_factory=list)
    waiting: list[str] = field(default_factory=list)  # upstream stages whose shard is not fresh


@dataclass
class StageResult:
    stage: str
    total: int
    reused: int = 0
    computed: int = 0
    failed_shards: list[dict] = field(default_factory=list)
    failed_frames: int = 0
    seconds: float = 0.0


def shard_name(index: int) -> str:
    return f"{index:05d}"


def record_is_fresh(stage_dir: Path, rec: ShardRecord | None, key: ShardKey, frames: list[str]) -> tuple[bool, str]:
    """Is the recorded shard reusable for ``key`` and ``frames``? Returns (fresh, reason)."""
    if rec is None:
        return False, "missing"
    if not rec.key.matches(key):
        if rec.key.stage_version != key.stage_version:
            return False, "stage version changed"
        if rec.key.config_hash != key.config_hash:
            return False, "config changed"
        return False, "inputs changed"
    if rec.frames != frames:
        return False, "frames changed"
    path = stage_dir / rec.file
    if not path.exists():
        return False, "file missing"
    try:
        if file_sha256(path) != rec.sha256:
            return False, "file changed on disk"
        if footer_rows(path) != rec.rows:
            return False, "row count mismatch"
    except (SchemaError, OSError):
        return False, "file unreadable"
    return True, "fresh"


class Runner:
    """Plans and runs the stages of one run directory."""

    def __init__(self, config, stages: dict[str, Stage] | None = None, executor=None, console=None):
        from labelfactory.stages import all_stages

        self.config = config
        self.stages = stages or all_stages()
        self.run_dir = Path(config.run.dir).resolve()
        self.executor = executor
        self.progress = StageProgress(console=console)
        self._adapter = None
        self._token = uuid.uuid4().hex
        self._validate_dag()

    # ------------------------------------------------------------------ planning
    def _validate_dag(self) -> None:
        seen: set[str] = set()
        for name, stage in self.stages.items():
            for inp in stage.inputs:
                if inp not in seen:
                    raise StageError(f"stage {name} reads {inp!r}, which is not an earlier registered stage",
                                     fix="order STAGE_MODULES in stages/__init__.py by dependency")
            seen.add(name)

    def stage_dir(self, name: str) -> Path:
        return self.run_dir / name

    def config_hash(self, stage: Stage) -> str:
        return stage_config_hash(self.config, stage.name, stage.uses)

    def downstream(self, name: str) -> list[str]:
        out, frontier = [], {name}
        for n, st in self.stages.items():
            if frontier & set(st.inputs):
                out.append(n)
                frontier.add(n)
        return out

    def upstream_closure(self, name: str) -> list[str]:
        need, order = {name}, []
        for n in reversed(list(self.stages)):
            if n in need:
                order.append(n)
                need |= set(self.stages[n].inputs)
                if self.stages[n].kind == "map" and n != "ingest":
                    need.add("ingest")
        return list(reversed(order))

    def adapter(self):
        if self._adapter is None:
            from labelfactory.data.adapters import make_adapter

            self._adapter = make_adapter(self.config.dataset)
        return self._adapter

    def _ingest_plan(self) -> list[ShardPlan]:
        adapter = self.adapter()
        frame_ids = list(adapter.list_frames())
        if self.config.dataset.max_frames:
            frame_ids = frame_ids[: self.config.dataset.max_frames]
        dupes = sorted({f for f in frame_ids if frame_ids.count(f) > 1}) if len(set(frame_ids)) != len(frame_ids) else []
        if dupes:
            raise LabelFactoryError(f"duplicated frame ids {dupes[:5]}", where=self.config.dataset.root,
                                    fix="each frame id must be unique in the dataset")
        if not frame_ids:
            raise LabelFactoryError("dataset has no frames", where=self.config.dataset.root,
                                    fix="check dataset.root / dataset.version")
        stage = self.stages["ingest"]
        size = max(1, self.config.run.shard_size)
        plans = []
        cfg_hash = self.config_hash(stage)
        for i in range(0, len(frame_ids), size):
            frames = frame_ids[i : i + size]
            fp = canonical_hash([adapter.fingerprint(f) for f in frames])
            key = ShardKey(stage.version, cfg_hash, {"dataset": fp})
            name = shard_name(i // size)
            fresh, reason = record_is_fresh(self.stage_dir("ingest"), read_record(self.stage_dir("ingest"), name), key, frames)
            plans.append(ShardPlan(name, frames, key, fresh, reason))
        return plans

    def _external_fingerprint(self, stage: Stage) -> str:
        """Fingerprint of the files a stage's config points at (sizes, mtimes, names; cached per run)."""
        cache = self.__dict__.setdefault("_external_cache", {})
        if stage.name not in cache:
            entries = []
            for item in stage.external_inputs(getattr(self.config, stage.name)):
                path = Path(item)
                files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
                for f in files:
                    st = f.stat() if f.exists() else None
                    entries.append([str(f), st.st_size if st else -1, st.st_mtime_ns if st else -1])
            cache[stage.name] = canonical_hash(entries)
        return cache[stage.name]

    def _fit_fingerprint(self, name: str) -> str | None:
        rec = read_record(self.stage_dir(name), FIT_SHARD)
        return rec.sha256 if rec is not None else None

    def plan_map(self, stage: Stage, plans: dict[str, list[ShardPlan]]) -> list[ShardPlan]:
        if stage.name == "ingest":
            return self._ingest_plan()
        ingest_plans = plans["ingest"]
        cfg_hash = self.config_hash(stage)
        out = []
        for ip in ingest_plans:
            ing_rec = read_record(self.stage_dir("ingest"), ip.shard)
            inputs: dict[str, str] = {}
            files: dict[str, str] = {}
            excluded: dict[str, dict] = {}
            ready = True
            waiting: list[str] = []
            for name in dict.fromkeys(("ingest", *stage.inputs)):
                up = self.stages[name]
                if up.kind == "fit":
                    fp = self._fit_fingerprint(name) if plans.get(name) and plans[name][0].fresh else None
                    if fp is None:
                        ready = False
                        waiting.append(name)
                        continue
                    inputs[name] = fp
                    continue
                upp = next((p for p in plans[name] if p.shard == ip.shard), None)
                rec = read_record(self.stage_dir(name), ip.shard)
                if upp is None or not upp.fresh or rec is None:
                    ready = False
                    waiting.append(name)
                    continue
                if name in stage.inputs:
                    inputs[name] = rec.sha256
                files[name] = str(self.stage_dir(name) / rec.file)
                for f in rec.failed:
                    excluded.setdefault(f["frame_id"], {"frame_id": f["frame_id"], "error": "UpstreamFailed",
                                                        "message": f"failed in {name}: {f['error']}"})
            if not ready or ing_rec is None:
                out.append(ShardPlan(ip.shard, ip.frames, None, False, "upstream not ready", waiting=waiting or ["ingest"]))
                continue
            frames = [f for f in ing_rec.frames if f not in excluded]
            if stage.external_inputs is not None:
                inputs["external"] = self._external_fingerprint(stage)
            key = ShardKey(stage.version, cfg_hash, inputs)
            fresh, reason = record_is_fresh(self.stage_dir(stage.name), read_record(self.stage_dir(stage.name), ip.shard), key, frames)
            out.append(ShardPlan(ip.shard, frames, key, fresh, reason, files, list(excluded.values())))
        return out

    def plan_fit(self, stage: Stage, plans: dict[str, list[ShardPlan]]) -> list[ShardPlan]:
        inputs: dict[str, str] = {}
        for name in stage.inputs:
            up = plans.get(name) or []
            if not up or not all(p.fresh for p in up):
                return [ShardPlan(FIT_SHARD, [], None, False, "upstream not ready")]
            if self.stages[name].kind == "fit":
                inputs[name] = self._fit_fingerprint(name) or ""
            else:
                recs = read_records(self.stage_dir(name))
                inputs[name] = canonical_hash([recs[p.shard].sha256 for p in up])
        key = ShardKey(stage.version, self.config_hash(stage), inputs)
        rec = read_record(self.stage_dir(stage.name), FIT_SHARD)
        fresh, reason = self._fit_fresh(stage, rec, key)
        return [ShardPlan(FIT_SHARD, [], key, fresh, reason)]

    def _fit_fresh(self, stage: Stage, rec: ShardRecord | None, key: ShardKey) -> tuple[bool, str]:
        if rec is None:
            return False, "missing"
        if not rec.key.matches(key):
            return False, "config changed" if rec.key.config_hash != key.config_hash else "inputs changed"
        art = self.stage_dir(stage.name) / FIT_SHARD
        if not art.is_dir() or artifact_hash(art) != rec.sha256:
            return False, "artifact changed on disk"
        return True, "fresh"

    def plan(self, stage_names: list[str] | None = None) -> dict[str, list[ShardPlan]]:
        """Plan every stage (in DAG order) as if upstream stages were already fresh where they are."""
        plans: dict[str, list[ShardPlan]] = {}
        for name, stage in self.stages.items():
            if stage_names is not None and name not in stage_names:
                continue
            plans[name] = self.plan_map(stage, plans) if stage.kind == "map" else self.plan_fit(stage, plans)
        return plans

    # ------------------------------------------------------------------ running
    @contextmanager
    def _lock(self) -> Iterator[None]:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with open(self.run_dir / ".lock", "w") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise StageError("another labelfactory run is using this run directory", where=self.run_dir,
                                 fix="wait for it to finish, or use another run.dir") from None
            yield

    def run(self, until: str | None = None, only: list[str] | None = None, force: list[str] | None = None) -> list[StageResult]:
        """Run stages in dependency order: all, up to ``until`` (inclusive), or ``only`` some."""
        force = list(force or [])
        for name in [*(force), *([until] if until else []), *(only or [])]:
            if name not in self.stages:
                raise StageError(f"unknown stage {name!r}", fix=f"use one of {', '.join(self.stages)}")
        targets = list(self.stages)
        if until:
            targets = self.upstream_closure(until)
        if only:
            targets = [n for n in self.stages if n in only]
        results: list[StageResult] = []
        with self._lock():
            write_config(self.config, self.run_dir / "config.toml")
            plans: dict[str, list[ShardPlan]] = {}
            needed = {n for t in targets for n in self.upstream_closure(t)} | set(targets)
            for name, stage in self.stages.items():
                if name not in needed:
                    continue
                if stage.kind == "map":
                    plans[name] = self.plan_map(stage, plans)
                else:
                    plans[name] = self.plan_fit(stage, plans)
                if name not in targets:
                    if not all(p.fresh for p in plans[name]):
                        stale = sum(not p.fresh for p in plans[name])
                        raise StageError(f"upstream stage {name} has {stale} stale or missing shard(s)",
                                         fix=f"run `labelfactory {name}` first, or `labelfactory run --until {targets[-1]}`")
                    continue
                if name in force:
                    for p in plans[name]:
                        p.fresh, p.reason = False, "forced"
                result = self._run_stage(stage, plans[name])
                results.append(result)
                plans[name] = self.plan_map(stage, plans) if stage.kind == "map" else self.plan_fit(stage, plans)
                self._write_failures()
                if result.failed_shards:
                    first = result.failed_shards[0]
                    raise StageError(f"stage {name}: {len(result.failed_shards)} shard(s) failed; first: {first['message']}",
                                     where=f"{name}/{first['shard']}",
                                     fix=(first["fix"] + "; " if first["fix"] else "")
                                     + "all failures are listed in _failures.parquet of the run directory")
                (self.stage_dir(name) / "_SUCCESS").write_text(f"{time.time()}\n")
        failed = sum(self.failed_frames(r.stage) for r in results)
        if failed:
            raise PartialRunError(f"{failed} frame(s) failed and were skipped; the rest completed",
                                  where=self.run_dir / "_failures.parquet",
                                  fix="fix the inputs named there and rerun: only affected shards are recomputed")
        return results

    def failed_frames(self, stage: str) -> int:
        """Frames of ``stage``'s current shards that failed in that stage (upstream failures excluded)."""
        return sum(sum(f["error"] != "UpstreamFailed" for f in rec.failed)
                   for rec in read_records(self.stage_dir(stage)).values())

    def _executor(self):
        if self.executor is None:
            from labelfactory.runtime.executor import make_executor

            self.executor = make_executor(self.config.run.workers, self.config.run.scheduler, self.config.run.retries)
        return self.executor

    def _run_stage(self, stage: Stage, plans: list[ShardPlan]) -> StageResult:
        t0 = time.time()
        result = StageResult(stage.name, total=len(plans), reused=sum(p.fresh for p in plans))
        todo = [p for p in plans if not p.fresh]
        stage_dir = self.stage_dir(stage.name)
        stage_dir.mkdir(parents=True, exist_ok=True)
        self._remove_stale_temps(stage_dir)
        if stage.kind == "fit":
            if todo:
                self._run_fit(stage, todo[0])
                result.computed = 1
        elif todo:
            blocked = [p for p in todo if p.key is None]
            if blocked:
                raise StageError(f"stage {stage.name}: shard {blocked[0].shard} of upstream stage(s) "
                                 f"{', '.join(blocked[0].waiting)} changed or vanished while this run was in progress",
                                 where=self.run_dir,
                                 fix="make sure no other process writes this run directory (e.g. orphaned cluster "
                                     "tasks of a killed run), then rerun")
            cfg_dict = config_to_dict(self.config)
            tasks = [
                ShardTask(str(self.run_dir), stage.name, p.shard, p.frames, asdict(p.key), cfg_dict,
                          p.upstream_files, self._artifacts(stage), self.config.run.on_error, p.excluded, self._token)
                for p in todo
            ]
            keys = [f"{stage.name}-{p.shard}-{p.key.config_hash[:8]}-{time.time_ns()}" for p in todo]
            with self.progress.stage(stage.name, len(plans), done=result.reused) as bar:
                for task, out in self._executor().run(execute_map_shard, tasks, keys, stage.resources):
                    if isinstance(out, BaseException):
                        frame_id = getattr(out, "frame_id", "")
                        result.failed_shards.append({"shard": task.shard, "frame_id": frame_id,
                                                     "error": getattr(out, "error", "") or type(out).__name__,
                                                     "message": _message(out),
                                                     "fix": getattr(out, "fix", None) or ""})
                        self._write_shard_failure(stage, task.shard, result.failed_shards[-1])
                        bar.advance(failed=True)
                        if self.config.run.on_error == "fail" and getattr(self.executor, "name", "") == "serial":
                            break
                        continue
                    self._clear_shard_failure(stage, task.shard)
                    result.computed += 1
                    result.failed_frames += sum(f["error"] != "UpstreamFailed" for f in out["failed"])
                    bar.advance()
            write_summary(stage_dir, stage.name, stage.version, self.config_hash(stage), [p.shard for p in plans])
        result.seconds = time.time() - t0
        self._prune(stage, plans)
        self.progress.summary(result)
        return result

    @staticmethod
    def _remove_stale_temps(stage_dir: Path) -> None:
        """Temp files of a killed earlier run (we hold the run lock, so none is in use)."""
        for tmp in [*stage_dir.glob(".*.tmp-*"), *(stage_dir / "_manifest").glob(".*.tmp-*")]:
            if tmp.is_dir():
                remove_tree(tmp)
            else:
                tmp.unlink(missing_ok=True)

    def _artifacts(self, stage: Stage) -> dict[str, str]:
        return {n: str(self.stage_dir(n) / FIT_SHARD) for n in stage.inputs if self.stages[n].kind == "fit"}

    def _prune(self, stage: Stage, plans: list[ShardPlan]) -> None:
        """Remove shards of an earlier partition that no plan refers to (keeps reads exact)."""
        if stage.kind != "map":
            return
        keep = {f"part-{p.shard}.parquet" for p in plans}
        for path in self.stage_dir(stage.name).glob("part-*.parquet"):
            if path.name not in keep:
                path.unlink()
                rec = self.stage_dir(stage.name) / "_manifest" / f"{path.stem[5:]}.json"
                rec.unlink(missing_ok=True)

    def _failure_path(self, stage: Stage, shard: str) -> Path:
        return self.stage_dir(stage.name) / "_manifest" / "_failed" / f"{shard}.json"

    def _write_shard_failure(self, stage: Stage, shard: str, info: dict) -> None:
        import json

        write_bytes_atomic(self._failure_path(stage, shard), json.dumps({**info, "time": time.time()}).encode())

    def _clear_shard_failure(self, stage: Stage, shard: str) -> None:
        self._failure_path(stage, shard).unlink(missing_ok=True)

    def _run_fit(self, stage: Stage, plan: ShardPlan) -> None:
        """Train in this process, or — when the stage declares resources and a cluster is in use —
        as one task on a worker that advertises them (e.g. ``dask worker --resources GPU=1``)."""
        from labelfactory.runtime.fit import FitTask, execute_fit, execute_fit_task

        executor = self._executor()
        if stage.resources and getattr(executor, "name", "") == "dask" and executor.has_resources(stage.resources):
            task = FitTask(config_to_dict(self.config), stage.name, asdict(plan.key))
            key = f"{stage.name}-fit-{plan.key.config_hash[:8]}-{time.time_ns()}"
            for _, out in executor.run(execute_fit_task, [task], [key], stage.resources):
                if isinstance(out, BaseException):
                    raise out
            return
        execute_fit(self, stage, plan)

    def _write_failures(self) -> None:
        """Rewrite ``_failures.parquet`` from every stage's records and failed-shard notes."""
        import datetime as dt
        import json

        rows = []
        for name in self.stages:
            sdir = self.stage_dir(name)
            for rec in read_records(sdir).values():
                for f in rec.failed:
                    rows.append({"stage": name, "shard": rec.shard, "frame_id": f["frame_id"], "error": f["error"],
                                 "message": f["message"], "time": dt.datetime.fromtimestamp(rec.created, dt.UTC).isoformat()})
            for path in sorted((sdir / "_manifest" / "_failed").glob("*.json")):
                info = json.loads(path.read_text())
                rows.append({"stage": name, "shard": path.stem, "frame_id": info.get("frame_id", ""),
                             "error": info.get("error", ""), "message": info.get("message", ""),
                             "time": dt.datetime.fromtimestamp(info.get("time", 0), dt.UTC).isoformat()})
        path = self.run_dir / "_failures.parquet"
        if not rows:
            path.unlink(missing_ok=True)
            return
        from labelfactory.store.atomic import atomic_path

        with atomic_path(path) as tmp:
            pq.write_table(pa.Table.from_pylist(rows, schema=FAILURES), tmp)

    def close(self) -> None:
        if self.executor is not None:
            self.executor.close()


def _message(exc: BaseException) -> str:
    """An error's text without its fix line: ``where: message`` for domain errors."""
    if isinstance(exc, LabelFactoryError):
        return f"{exc.where}: {exc.message}" if exc.where else exc.message
    return repr(exc)


def artifact_hash(path: Path) -> str:
    """Content hash of an artifact directory (relative names + file hashes, sorted)."""
    entries = []
    for f in sorted(p for p in Path(path).rglob("*") if p.is_file()):
        entries.append([str(f.relative_to(path)), file_sha256(f)])
    return canonical_hash(entries)


def remove_tree(path: Path) -> None:
    if path.exists():
        shutil.rmtree(path)
