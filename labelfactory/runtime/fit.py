"""Fit stages: read all input shards (streaming), write one artifact directory atomically.

``<stage>/artifact/`` is replaced only when ``fit`` returns; ``<stage>/_work/<key>/`` survives a
crash so training resumes from its last good checkpoint. The record's sha256 is the artifact's
content hash, the fingerprint downstream stages key on.
"""

from __future__ import annotations

import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.config import canonical_hash
from labelfactory.data.frame import Frame
from labelfactory.data.rows import frame_from_row
from labelfactory.runtime.stage import FitContext, Stage
from labelfactory.schemas import FRAMES
from labelfactory.store.manifest import ShardRecord, read_record, read_records, write_record
from labelfactory.store.shards import read_shard


def _iter_frames(runner) -> Iterator[tuple[str, list[Frame]]]:
    for shard, rec in sorted(read_records(runner.stage_dir("ingest")).items()):
        tbl = read_shard(runner.stage_dir("ingest") / rec.file, FRAMES, stage="ingest")
        yield rec.shard, [frame_from_row(r) for r in tbl.to_pylist()]


@dataclass
class FitTask:
    """A fit stage as a picklable task (config as a dict, the planned key)."""

    config: dict
    stage: str
    key: dict


def execute_fit_task(task: FitTask) -> dict:
    """Run a fit stage on a dask worker: rebuild the runner there and train into the run dir."""
    from labelfactory.config import config_from_dict
    from labelfactory.runtime.runner import FIT_SHARD, Runner, ShardPlan
    from labelfactory.store.manifest import ShardKey

    runner = Runner(config_from_dict(task.config))
    plan = ShardPlan(FIT_SHARD, [], ShardKey(**task.key), False, "submitted")
    execute_fit(runner, runner.stages[task.stage], plan)
    return {"stage": task.stage, "pid": os.getpid()}


def execute_fit(runner, stage: Stage, plan) -> None:
    from labelfactory.runtime.runner import FIT_SHARD, artifact_hash, remove_tree

    t0 = time.time()
    stage_dir = runner.stage_dir(stage.name)
    work = stage_dir / "_work" / canonical_hash(plan.key.__dict__)[:16]
    work.mkdir(parents=True, exist_ok=True)
    tmp = stage_dir / f".artifact.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)

    def read(name: str) -> Iterator[tuple[Frame, pa.Table]]:
        up = runner.stages[name]
        for shard, frames in _iter_frames(runner):
            rec = read_record(runner.stage_dir(name), shard)
            if rec is None:
                continue
            tbl = read_shard(runner.stage_dir(name) / rec.file, up.schema, stage=name)
            failed = {f["frame_id"] for f in rec.failed}
            for fr in frames:
                if fr.frame_id in failed:
                    continue
                yield fr, tbl.filter(pc.equal(tbl["frame_id"], fr.frame_id))

    def frames() -> Iterator[Frame]:
        for _, frs in _iter_frames(runner):
            yield from frs

    ctx = FitContext(
        cfg=getattr(runner.config, stage.name),
        config=runner.config,
        out_dir=tmp,
        work_dir=work,
        artifacts={n: runner.stage_dir(n) / FIT_SHARD for n in stage.inputs if runner.stages[n].kind == "fit"},
        read=read,
        frames=frames,
    )
    try:
        stage.fit(ctx)
        final = stage_dir / FIT_SHARD
        old = stage_dir / f".artifact.old-{uuid.uuid4().hex[:8]}"
        if final.exists():
            os.replace(final, old)
        os.replace(tmp, final)
        remove_tree(old)
    finally:
        remove_tree(tmp)
    rec = ShardRecord(stage=stage.name, shard=FIT_SHARD, key=plan.key, frames=[], rows=0, file=FIT_SHARD,
                      sha256=artifact_hash(stage_dir / FIT_SHARD), seconds=time.time() - t0)
    write_record(stage_dir, rec)
