"""Artifact store: atomic Parquet shards, per-shard manifest records, fingerprints, reading helpers."""

from labelfactory.store.shards import read_stage, read_shard, write_shard  # noqa: F401
