"""Parquet shards: write atomically with schema metadata, read back with validation.

A stage directory holds ``part-<shard>.parquet`` files plus ``_manifest/`` records; names
starting with ``_`` or ``.`` are ignored by pyarrow datasets, so
``pyarrow.dataset.dataset(run_dir / "gbs")``, ``pandas.read_parquet`` and duckdb's
``read_parquet('runs/demo/gbs/*.parquet')`` read exactly the finished shards.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from labelfactory.errors import SchemaError
from labelfactory.store.atomic import atomic_path, file_sha256

SHARD_PREFIX = "part-"
SHARD_SUFFIX = ".parquet"


def shard_filename(shard: str) -> str:
    return f"{SHARD_PREFIX}{shard}{SHARD_SUFFIX}"


def conform(table: pa.Table, schema: pa.Schema, where: str) -> pa.Table:
    """Cast ``table`` to ``schema`` (column order, types, field metadata); missing columns fail."""
    missing = [f.name for f in schema if f.name not in table.column_names]
    extra = [c for c in table.column_names if c not in schema.names]
    if missing or extra:
        raise SchemaError(f"table does not match the stage schema (missing {missing}, unexpected {extra})",
                          where=where, fix="this is a bug in the stage: its rows must follow schemas/")
    try:
        return table.select(schema.names).cast(schema)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
        raise SchemaError(f"cannot cast rows to the stage schema: {exc}", where=where) from None


def write_shard(table: pa.Table, path: str | Path, schema: pa.Schema, metadata: dict[str, str]) -> tuple[int, str]:
    """Write ``table`` atomically to ``path``; returns (rows, sha256 of the file)."""
    path = Path(path)
    table = conform(table, schema, str(path))
    meta = {**(schema.metadata or {}), **{k.encode(): str(v).encode() for k, v in metadata.items()}}
    table = table.replace_schema_metadata(meta)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", row_group_size=64 * 1024)
    return table.num_rows, file_sha256(path)


def footer_rows(path: str | Path) -> int:
    """Row count from the Parquet footer; raises SchemaError when the file is not readable Parquet."""
    try:
        return pq.ParquetFile(path).metadata.num_rows
    except FileNotFoundError:
        raise SchemaError("shard file is missing", where=path, fix="rerun the stage; it will be recomputed") from None
    except (pa.ArrowInvalid, OSError) as exc:
        raise SchemaError(f"not a readable Parquet file ({exc})", where=path,
                          fix="delete it or rerun the stage; a corrupt shard is recomputed") from None


def read_shard(path: str | Path, schema: pa.Schema | None = None, stage: str | None = None) -> pa.Table:
    """Read one shard, checking it belongs to ``stage`` and carries every column of ``schema``."""
    path = Path(path)
    footer_rows(path)
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise SchemaError(f"cannot read shard: {exc}", where=path, fix="rerun the stage to recompute it") from None
    meta = table.schema.metadata or {}
    if stage is not None:
        found = meta.get(b"labelfactory.stage", b"").decode()
        if found != stage:
            raise SchemaError(f"shard was written by stage {found or 'unknown (not a labelfactory file)'!r}, expected {stage!r}",
                              where=path, fix=f"point at the {stage} stage directory")
    if schema is not None:
        missing = [n for n in schema.names if n not in table.column_names]
        if missing:
            raise SchemaError(f"shard lacks columns {missing}", where=path,
                              fix="it was written by another version; rerun with --force for this stage")
    return table


def read_stage(stage_dir: str | Path, columns: list[str] | None = None) -> pa.Table:
    """All finished shards of a stage directory as one table (shard order)."""
    stage_dir = Path(stage_dir)
    files = sorted(stage_dir.glob(f"{SHARD_PREFIX}*{SHARD_SUFFIX}"))
    if not files:
        raise SchemaError("no shards found", where=stage_dir, fix="run the stage first (labelfactory run)")
    tables = [pq.read_table(f, columns=columns) for f in files]
    return pa.concat_tables(tables, promote_options="default")
