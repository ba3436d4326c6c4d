"""Shard tasks: what runs on a worker. Pure functions of a small picklable :class:`ShardTask`."""

from __future__ import annotations

import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.errors import LabelFactoryError, StageError
from labelfactory.store.manifest import ShardKey, ShardRecord, write_record
from labelfactory.store.shards import read_shard, shard_filename, write_shard

STAGE_META = "labelfactory.stage"


@dataclass
class ShardTask:
    """One shard of one map stage. Paths are absolute strings; ``config`` is the run config as a dict."""

    run_dir: str
    stage: str
    shard: str
    frames: list[str]
    key: dict
    config: dict
    upstream_files: dict[str, str] = field(default_factory=dict)
    artifacts: dict[str, str] = field(default_factory=dict)
    on_error: str = "fail"
    excluded: list[dict] = field(default_factory=list)  # frames failed upstream: {frame_id, error, message}
    run_token: str = ""  # one per Runner.run: worker-side caches never outlive a run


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


def _rows_of(table: pa.Table, frame_id: str) -> pa.Table:
    if "frame_id" not in table.column_names:
        return table
    return table.filter(pc.equal(table["frame_id"], frame_id))


_ADAPTERS: dict[str, object] = {}


def _cached_adapter(dataset_cfg, run_token: str):
    """One adapter per process, run and dataset config: the dataset's tables are parsed once per
    run on each worker, not once per shard, and never reused by a later run (tables may change)."""
    from labelfactory.config import canonical_hash
    from labelfactory.data import adapters

    key = canonical_hash([run_token, dataset_cfg.model_dump(mode="json")])
    if key not in _ADAPTERS:
        _ADAPTERS.clear()
        _ADAPTERS[key] = adapters.make_adapter(dataset_cfg)
    return _ADAPTERS[key]


def _frame_source(task: ShardTask, cfg, stage_cfg):
    """Callable frame_id -> Frame: the adapter for ingest, the ingest shard rows otherwise."""
    if task.stage == "ingest":
        return _cached_adapter(cfg.dataset, task.run_token).load
    from labelfactory.data.rows import frame_from_row
    from labelfactory.schemas import FRAMES

    frames_tbl = read_shard(task.upstream_files["ingest"], FRAMES, stage="ingest")
    by_id = {r["frame_id"]: r for r in frames_tbl.to_pylist()}

    def load(frame_id: str):
        return frame_from_row(by_id[frame_id])

    return load


def execute_map_shard(task: ShardTask) -> dict:
    """Run one shard: per-frame ``run_frame``, concatenate, write atomically, write the record."""
    from labelfactory.config import config_from_dict
    from labelfactory.runtime.stage import FrameContext
    from labelfactory.stages import all_stages

    t0 = time.time()
    cfg = config_from_dict(task.config)
    stage = all_stages()[task.stage]
    stage_cfg = getattr(cfg, stage.name)
    artifacts = {k: Path(v) for k, v in task.artifacts.items()}
    upstream = {
        name: read_shard(path, all_stages()[name].schema, stage=name)
        for name, path in task.upstream_files.items()
        if name in stage.inputs
    }
    load_frame = _frame_source(task, cfg, stage_cfg)
    state = stage.setup(stage_cfg, cfg, artifacts) if stage.setup else None

    tables: list[pa.Table] = []
    failed: list[dict] = list(task.excluded)
    for frame_id in task.frames:
        try:
            frame = load_frame(frame_id)
            ctx = FrameContext(
                frame_id=frame_id,
                frame=frame,
                cfg=stage_cfg,
                config=cfg,
                inputs={name: _rows_of(t, frame_id) for name, t in upstream.items()},
                artifacts=artifacts,
                state=state,
            )
            out = stage.run_frame(ctx)
            if out is None:
                raise StageError(f"stage {stage.name} returned no table", where=f"frame {frame_id}")
            tables.append(out)
        except Exception as exc:  # noqa: BLE001 - recorded or re-raised with context below
            if isinstance(exc, LabelFactoryError):
                message = f"{exc.where}: {exc.message}" if exc.where else exc.message
                fix = exc.fix
            else:
                message = f"{exc!r}\n{traceback.format_exc(limit=6)}"
                fix = None
            if task.on_error == "skip":
                failed.append({"frame_id": frame_id, "error": type(exc).__name__,
                               "message": message + (f" (fix: {fix})" if fix else "")})
                continue
            raise FrameFailed(
                f"stage {stage.name} failed on frame {frame_id}: {message}",
                where=f"{task.stage}/{task.shard}",
                fix=fix or "fix the input named above, or rerun with --on-error skip to record it and continue",
                frame_id=frame_id,
                error=type(exc).__name__,
            ) from None

    table = pa.concat_tables([t.cast(stage.schema) if t.schema != stage.schema else t for t in tables]) if tables else stage.schema.empty_table()
    stage_dir = Path(task.run_dir) / stage.name
    fname = shard_filename(task.shard)
    meta = {
        STAGE_META: stage.name,
        "labelfactory.stage_version": stage.version,
        "labelfactory.config_hash": task.key["config_hash"],
        "labelfactory.shard": task.shard,
    }
    if stage.shard_metadata is not None:
        meta.update({f"labelfactory.{k}": str(v) for k, v in stage.shard_metadata(stage_cfg).items()})
    rows, sha = write_shard(table, stage_dir / fname, stage.schema, meta)
    record = ShardRecord(
        stage=stage.name,
        shard=task.shard,
        key=ShardKey(**task.key),
        frames=list(task.frames),
        rows=rows,
        file=fname,
        sha256=sha,
        failed=failed,
        seconds=time.time() - t0,
    )
    write_record(stage_dir, record)
    return asdict(record)
