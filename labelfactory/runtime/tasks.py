"""Shard tasks: what runs on a worker. Pure functions of a small picklable :class:`ShardTask`.

A task of a source or map stage runs ``run_frame`` per frame; a task of a scene stage runs
``run_scene`` once over the scene's frames (:data:`RUNNERS`, by stage kind). Either way the task
writes its own shard and record through the :class:`~labelfactory.store.run.RunStore`.
"""

from __future__ import annotations

import json
import time
import traceback
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.errors import LabelFactoryError, StageError, error_text
from labelfactory.runtime.stage import FrameContext, SceneContext, Stage
from labelfactory.store.manifest import ShardKey, ShardRecord
from labelfactory.store.run import RunStore
from labelfactory.store.shards import read_shard

STAGE_META = "labelfactory.stage"
#: shard metadata: JSON ``{reason: {class: n}}`` of the rows the stage dropped (``ctx.count_dropped``).
DROPPED_META = "labelfactory.dropped"


@dataclass
class ShardTask:
    """One shard of one map stage. Paths are absolute strings; ``config`` is the run config as a dict."""

    run_dir: str
    stage: str
    shard: str
    frames: list[str]
    key: dict
    config: dict
    upstream_files: dict[str, list[str]] = field(default_factory=dict)  # stage -> shard files covering the frames
    artifacts: dict[str, str] = field(default_factory=dict)
    on_error: str = "fail"
    excluded: list[dict] = field(default_factory=list)  # frames failed upstream: {frame_id, error, message}
    run_token: str = ""  # one per Runner.run: worker-side caches never outlive a run
    adapter: object = None  # Stage.reads_adapter: the driver's adapter of these frames (adapters.for_worker), or None


class FrameFailed(StageError):
    """A frame failed with ``--on-error fail``; carries the frame id."""

    def __init__(self, message: str, *, where=None, fix=None, frame_id: str = "", error: str = ""):
        super().__init__(message, where=where, fix=fix)
        self.frame_id = frame_id
        self.error = error

    def __reduce__(self):
        return (_rebuild_failed, (self.message, self.where, self.fix, self.frame_id, self.error))


def _rebuild_failed(message, where, fix, frame_id, error):
    return FrameFailed(message, where=where, fix=fix, frame_id=frame_id, error=error)


def _rows_of(table: pa.Table, frame_ids: list[str]) -> pa.Table:
    """Rows of ``frame_ids`` (one id: equality, as fast as a filter gets; several: membership)."""
    if "frame_id" not in table.column_names:
        return table
    if len(frame_ids) == 1:
        return table.filter(pc.equal(table["frame_id"], frame_ids[0]))
    return table.filter(pc.is_in(table["frame_id"], value_set=pa.array(frame_ids, pa.string())))


_ADAPTERS: dict[str, object] = {}


def _cached_adapter(dataset_cfg, run_token: str, classes_cfg=None):
    """One adapter per process, run and dataset config, for a source task that carries none (a kind
    without ``for_frames``): the dataset's tables are parsed once per run on each worker, not once
    per shard, and never reused by a later run (tables may change). ``classes_cfg``: the run's
    classes section (its vocabulary names the GT classes)."""
    from labelfactory.config import canonical_hash
    from labelfactory.data import adapters

    vocabulary = None if classes_cfg is None else classes_cfg.vocabulary_obj()
    key = canonical_hash([run_token, dataset_cfg.model_dump(mode="json"), None if vocabulary is None else vocabulary.to_table()])
    if key not in _ADAPTERS:
        _ADAPTERS.clear()
        _ADAPTERS[key] = adapters.make_adapter(dataset_cfg, vocabulary)
    return _ADAPTERS[key]


def _task_adapter(task: ShardTask, cfg, stage: Stage, stage_cfg):
    """The dataset adapter the task reads (:meth:`Stage.reads_adapter_of`): the driver's adapter of
    its frames where it carries one, else this process's of the run; None for a stage that does not."""
    if not stage.reads_adapter_of(stage_cfg):
        return None
    return task.adapter or _cached_adapter(cfg.dataset, task.run_token, cfg.classes)


def _frame_source(task: ShardTask, stage: Stage, source: str, adapter):
    """Callable frame_id -> Frame: the task's dataset adapter for the source stage, the source
    stage's rows (the frame index) otherwise."""
    if stage.kind == "source":
        return adapter.load
    from labelfactory.data.rows import frame_from_row
    from labelfactory.schemas import FRAMES

    by_id = {}
    for path in task.upstream_files[source]:
        by_id.update({r["frame_id"]: r for r in read_shard(path, FRAMES, stage=source).to_pylist()})

    def load(frame_id: str):
        return frame_from_row(by_id[frame_id])

    return load


def _failure(exc: Exception) -> tuple[str, str | None]:
    """(message, fix) of an exception raised by stage code."""
    if isinstance(exc, LabelFactoryError):
        return error_text(exc), exc.fix
    return f"{exc!r}\n{traceback.format_exc(limit=6)}", None


def _run_frames(stage: Stage, task: ShardTask, load_frame, make_ctx, failed: list[dict],
                dropped: Counter) -> list[pa.Table]:
    """Source and map stages: ``run_frame`` per frame; with ``on_error=skip`` a failing frame is
    recorded in ``failed`` and the rest go on. Drops of finished frames are added to ``dropped``."""
    tables: list[pa.Table] = []
    for frame_id in task.frames:
        try:
            ctx = FrameContext(frame_id=frame_id, frame=load_frame(frame_id), **make_ctx([frame_id]))
            out = stage.run_frame(ctx)
            if out is None:
                raise StageError(f"stage {stage.name} returned no table", where=f"frame {frame_id}")
            tables.append(out)
            dropped.update(ctx.dropped)
        except Exception as exc:  # noqa: BLE001 - recorded or re-raised with context
            _fail(stage, task, exc, frame_id, failed)
    return tables


def _run_scene(stage: Stage, task: ShardTask, load_frame, make_ctx, failed: list[dict],
               dropped: Counter) -> list[pa.Table]:
    """Scene stages: one ``run_scene`` over all frames of the scene; a failure fails them all."""
    if not task.frames:
        return []
    try:
        frames = [load_frame(f) for f in task.frames]
        ctx = SceneContext(scene_id=frames[0].scene_id or frames[0].frame_id, frames=frames, **make_ctx(task.frames))
        out = stage.run_scene(ctx)
        if out is None:
            raise StageError(f"stage {stage.name} returned no table", where=f"scene {task.shard}")
        dropped.update(ctx.dropped)
        return [out]
    except Exception as exc:  # noqa: BLE001 - recorded or re-raised with context
        _fail(stage, task, exc, task.frames[0], failed, every=task.frames)
        return []


def _fail(stage: Stage, task: ShardTask, exc: Exception, frame_id: str, failed: list[dict],
          every: list[str] | None = None) -> None:
    message, fix = _failure(exc)
    if task.on_error == "skip":
        for f in every or [frame_id]:
            failed.append({"frame_id": f, "error": type(exc).__name__, "message": message + (f" (fix: {fix})" if fix else "")})
        return
    raise FrameFailed(
        f"stage {stage.name} failed on frame {frame_id}: {message}",
        where=f"{task.stage}/{task.shard}",
        fix=fix or "fix the input named above, or rerun with --on-error skip to record it and continue",
        frame_id=frame_id,
        error=type(exc).__name__,
    ) from None


def dropped_json(dropped: Counter) -> str:
    """``{(reason, class): n}`` as the JSON of :data:`DROPPED_META`: ``{reason: {class: n}}``, sorted."""
    nested: dict[str, dict[str, int]] = {}
    for (reason, cls), n in sorted(dropped.items()):
        nested.setdefault(reason, {})[cls] = n
    return json.dumps(nested, sort_keys=True)


RUNNERS = {"source": _run_frames, "map": _run_frames, "scene": _run_scene}


def execute_shard(task: ShardTask) -> dict:
    """Run one task of a sharded stage, write its shard and record atomically; returns the record."""
    from labelfactory.config import config_from_dict
    from labelfactory.stages import all_stages

    t0 = time.time()
    cfg = config_from_dict(task.config)
    cfg = cfg.model_copy(update={"run": cfg.run.model_copy(update={"dir": task.run_dir})})  # as the driver resolved it
    stages = all_stages()
    stage = stages[task.stage]
    source = next(n for n, s in stages.items() if s.kind == "source")
    stage_cfg = getattr(cfg, stage.name)
    artifacts = {k: Path(v) for k, v in task.artifacts.items()}
    upstream = {name: pa.concat_tables([read_shard(p, stages[name].schema, stage=name) for p in paths])
                for name, paths in task.upstream_files.items() if name in stage.inputs}
    adapter = _task_adapter(task, cfg, stage, stage_cfg)
    load_frame = _frame_source(task, stage, source, adapter)
    extra = {"adapter": adapter} if stage.reads_adapter is not None else {}
    state = stage.setup(stage_cfg, cfg, artifacts, **extra) if stage.setup else None

    def make_ctx(frame_ids: list[str]) -> dict:
        return {"section": stage_cfg, "run_config": cfg, "artifacts": artifacts, "state": state,
                "inputs": {name: _rows_of(t, frame_ids) for name, t in upstream.items()}}

    failed: list[dict] = list(task.excluded)
    dropped: Counter = Counter()
    tables = RUNNERS[stage.kind](stage, task, load_frame, make_ctx, failed, dropped)
    table = pa.concat_tables([t.cast(stage.schema) if t.schema != stage.schema else t for t in tables]) if tables else stage.schema.empty_table()
    meta = {
        STAGE_META: stage.name,
        "labelfactory.stage_version": stage.version,
        "labelfactory.config_hash": task.key["config_hash"],
        "labelfactory.shard": task.shard,
    }
    if stage.shard_metadata is not None:
        meta.update({f"labelfactory.{k}": str(v) for k, v in stage.shard_metadata(stage_cfg).items()})
    if dropped:
        meta[DROPPED_META] = dropped_json(dropped)
    record = ShardRecord(stage=stage.name, shard=task.shard, key=ShardKey(**task.key), frames=list(task.frames),
                         rows=0, file="", sha256="", failed=failed, seconds=time.time() - t0)
    RunStore(task.run_dir).write_shard(stage.name, task.shard, table, stage.schema, meta, record)
    return asdict(record)
