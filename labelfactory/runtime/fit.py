"""Fit stages: read every input shard (streaming), write one artifact directory atomically.

``<stage>/artifact/`` is replaced only when ``fit`` returns; ``<stage>/_work/<key>/`` survives a
crash so training resumes from its last good checkpoint. The record's sha256 is the artifact's
content hash, the fingerprint downstream stages key on. Everything here goes through the
:class:`~labelfactory.store.run.RunStore`; a worker needs only the run directory, the config and
the planned key (:class:`FitTask`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Iterator

import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.data.frame import Frame
from labelfactory.data.rows import frame_from_row
from labelfactory.runtime.stage import FitContext, Stage
from labelfactory.schemas import FRAMES
from labelfactory.store.manifest import ShardKey
from labelfactory.store.run import RunStore


@dataclass
class FitTask:
    """A fit stage as a picklable task: the run directory, the config as a dict, the planned key."""

    run_dir: str
    config: dict
    stage: str
    key: dict


def execute_fit_task(task: FitTask) -> dict:
    """Run a fit stage on a dask worker, training into the run directory."""
    from labelfactory.config import config_from_dict
    from labelfactory.stages import all_stages

    stages = all_stages()
    execute_fit(RunStore(task.run_dir), stages, stages[task.stage], config_from_dict(task.config), ShardKey(**task.key))
    return {"stage": task.stage, "pid": os.getpid()}


class _StageReader:
    """Per-frame rows of upstream sharded stages, in the source stage's shard order; one upstream
    shard in memory at a time (a scene shard spanning two frame groups is read once per group)."""

    def __init__(self, store: RunStore, stages: dict[str, Stage]):
        self.store, self.stages = store, stages
        self.source = next(n for n, s in stages.items() if s.kind == "source")

    def frame_groups(self) -> Iterator[list[Frame]]:
        for _, rec in sorted(self.store.records(self.source).items()):
            tbl = self.store.read_shard(self.source, rec.shard, FRAMES)
            yield [frame_from_row(r) for r in tbl.to_pylist()]

    def frames(self) -> Iterator[Frame]:
        for group in self.frame_groups():
            yield from group

    def read(self, name: str) -> Iterator[tuple[Frame, pa.Table]]:
        records = self.store.records(name)
        shard_of = {f: r.shard for r in records.values() for f in r.frames}
        failed = {f["frame_id"] for r in records.values() for f in r.failed}
        schema = self.stages[name].schema
        loaded: tuple[str, pa.Table] | None = None
        for group in self.frame_groups():
            for fr in group:
                shard = shard_of.get(fr.frame_id)
                if shard is None or fr.frame_id in failed:
                    continue
                if loaded is None or loaded[0] != shard:
                    loaded = (shard, self.store.read_shard(name, shard, schema))
                tbl = loaded[1]
                yield fr, tbl.filter(pc.equal(tbl["frame_id"], fr.frame_id))


def execute_fit(store: RunStore, stages: dict[str, Stage], stage: Stage, config, key: ShardKey) -> None:
    """Train ``stage`` into ``store`` for the planned ``key`` and record its artifact."""
    t0 = time.time()
    reader = _StageReader(store, stages)
    with store.new_artifact(stage.name) as out_dir:
        stage.fit(FitContext(
            section=getattr(config, stage.name),
            run_config=config,
            out_dir=out_dir,
            work_dir=store.work_dir(stage.name, key),
            artifacts={n: store.artifact_dir(n) for n in stage.inputs if stages[n].kind == "fit"},
            read=reader.read,
            frames=reader.frames,
        ))
    store.record_artifact(stage.name, key, seconds=time.time() - t0)

