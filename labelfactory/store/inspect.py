"""Human-readable description of a shard or a whole stage directory (``labelfactory inspect``)."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

from labelfactory.errors import SchemaError
from labelfactory.store.shards import footer_rows


def _describe_file(path: Path, rows: int) -> str:
    footer_rows(path)  # clear error for corrupt/foreign files
    pf = pq.ParquetFile(path)
    md = pf.metadata
    schema = pf.schema_arrow
    out = [f"file: {path}", f"rows: {md.num_rows}   row groups: {md.num_row_groups}   size: {path.stat().st_size} bytes"]
    meta = {k.decode(): v.decode(errors="replace") for k, v in (schema.metadata or {}).items() if not k.startswith(b"ARROW")}
    if meta:
        out.append("metadata:")
        out += [f"  {k}: {v}" for k, v in sorted(meta.items())]
    out.append("schema:")
    for f in schema:
        doc = (f.metadata or {}).get(b"doc", b"").decode()
        unit = (f.metadata or {}).get(b"unit", b"").decode()
        out.append(f"  {f.name}: {f.type}" + (f"  [{unit}]" if unit else "") + (f"  # {doc}" if doc else ""))
    for i in range(md.num_row_groups):
        rg = md.row_group(i)
        out.append(f"row group {i}: {rg.num_rows} rows, {rg.total_byte_size} bytes")
    if rows > 0 and md.num_rows:
        tbl = pf.read_row_group(0).slice(0, rows)
        out.append(f"first {tbl.num_rows} rows:")
        for r in tbl.to_pylist():
            out.append("  " + json.dumps(r, default=str)[:400])
    return "\n".join(out)


def describe(path: str | Path, rows: int = 5) -> str:
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("part-*.parquet"))
        if not files:
            raise SchemaError("no Parquet shards in this directory", where=path, fix="point at a stage directory such as runs/demo/gbs")
        total = sum(footer_rows(f) for f in files)
        head = [f"stage directory: {path}", f"shards: {len(files)}   rows: {total}"]
        summary = path / "_manifest.json"
        if summary.exists():
            s = json.loads(summary.read_text())
            head.append(f"stage: {s.get('stage')}  version: {s.get('stage_version')}  config hash: {s.get('config_hash', '')[:16]}")
        return "\n".join(head) + "\n\n" + _describe_file(files[0], rows)
    if not path.exists():
        raise SchemaError("no such file", where=path, fix="check the path")
    return _describe_file(path, rows)
