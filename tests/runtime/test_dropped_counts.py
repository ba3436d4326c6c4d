"""The runtime sums what a stage reports with ``ctx.count_dropped`` over a shard's finished frames
into the shard's ``labelfactory.dropped`` metadata (``{reason: {class: n}}``), for every shard;
rows stay what they were. Checked on detect2d's score floor: the rows a higher ``min_score``
loses are exactly the ones its shards count under ``score<t``."""

from __future__ import annotations

import json
from collections import Counter

import pyarrow.parquet as pq

from labelfactory.config import load_config
from labelfactory.runtime.runner import Runner
from labelfactory.store.run import RunStore
from labelfactory.summary import dropped
from tests.distributed.pipeline import overrides


def _detect2d(run_dir, dataset, *extra: str) -> RunStore:
    runner = Runner(load_config(None, [*overrides(run_dir, dataset, 4), "detect2d.nms_iou=1.0", *extra]))
    try:
        runner.run(until="detect2d")
    finally:
        runner.close()
    return runner.store


def _classes(store: RunStore) -> Counter:
    return Counter(store.read_table("detect2d", columns=["class_name"])["class_name"].to_pylist())


def test_shard_metadata_counts_the_rows_a_stage_drops(tiny_dataset, tmp_path):
    low = _detect2d(tmp_path / "low", tiny_dataset, "detect2d.min_score=0.0")
    high = _detect2d(tmp_path / "high", tiny_dataset, "detect2d.min_score=0.5")
    lost = _classes(low) - _classes(high)
    assert sum(lost.values()) > 0
    assert dropped(high, "detect2d")["score<0.5"] == dict(lost)
    assert "score<0" not in dropped(low, "detect2d")
    shards = sorted((high.stage_dir("detect2d")).glob("part-*.parquet"))
    per_shard = [json.loads(pq.read_schema(p).metadata.get(b"labelfactory.dropped", b"{}")) for p in shards]
    assert len(shards) == 3 and sum(sum(d.get("score<0.5", {}).values()) for d in per_shard) == sum(lost.values())
    assert dropped(low, "ingest") == {}  # a stage that counts nothing carries no such key
