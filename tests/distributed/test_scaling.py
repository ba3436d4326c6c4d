"""Work that must not grow with the number of shards (structural checks; timings live in bench/)."""

from __future__ import annotations

import pytest

from labelfactory.config import load_config
from labelfactory.data import adapters
from labelfactory.runtime.runner import Runner
from tests.distributed.pipeline import overrides


def test_ingest_indexes_the_dataset_once_per_process_not_per_shard(tiny_dataset, tmp_path, monkeypatch):
    built = []
    real = adapters.make_adapter

    def counting(cfg, *args, **kwargs):
        built.append(cfg)
        return real(cfg, *args, **kwargs)

    monkeypatch.setattr(adapters, "make_adapter", counting)
    runner = Runner(load_config(None, overrides(tmp_path / "run", tiny_dataset, shard_size=2)))
    try:
        (result,) = runner.run(until="ingest")
    finally:
        runner.close()
    assert result.computed == 6
    assert len(built) <= 2, f"dataset indexed {len(built)} times for {result.computed} shards"
