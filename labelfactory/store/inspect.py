"""Human-readable description of a shard or a whole stage directory (``labelfactory inspect``)."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

from labelfactory.errors import SchemaError
from labelfactory.store.manifest import read_records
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


def _describe_artifact(path: Path) -> str:
    """A fit stage's directory: its artifact's files and ``model.json``."""
    art = path / "artifact"
    out = [f"fit stage directory: {path}", f"artifact: {art}"]
    out += [f"  {f.relative_to(art)}  {f.stat().st_size} bytes" for f in sorted(art.rglob("*")) if f.is_file()]
    info = art / "model.json"
    if info.is_file():
        out += ["model.json:", *("  " + line for line in json.dumps(json.loads(info.read_text()), indent=1).splitlines()[:80])]
    return "\n".join(out)


def _config_hash_lines(path: Path) -> list[str]:
    """One line per (stage version, config hash) the shard records carry, with its shard count."""
    counts: dict[tuple[str, str], int] = {}
    for rec in read_records(path).values():
        key = (rec.key.stage_version, rec.key.config_hash)
        counts[key] = counts.get(key, 0) + 1
    lines = [f"stage version {v}  config hash {h[:16]}: {n} shard(s)" for (v, h), n in sorted(counts.items())]
    if len(counts) > 1:
        lines.append(f"WARNING: shards of {len(counts)} different configs/versions (an interrupted run of another config?)")
    return lines


def describe(path: str | Path, rows: int = 5) -> str:
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("part-*.parquet"))
        if not files and (path / "artifact").is_dir():
            return _describe_artifact(path)
        if not files:
            raise SchemaError("no Parquet shards in this directory", where=path, fix="point at a stage directory such as runs/demo/gbs")
        total = sum(footer_rows(f) for f in files)
        head = [f"stage directory: {path}", f"shards: {len(files)}   rows: {total}"]
        summary = path / "_manifest.json"
        if summary.exists():
            s = json.loads(summary.read_text())
            head.append(f"stage: {s.get('stage')}  version: {s.get('stage_version')}")
        head += _config_hash_lines(path)
        return "\n".join(head) + "\n\n" + _describe_file(files[0], rows)
    if not path.exists():
        raise SchemaError("no such file", where=path, fix="check the path")
    return _describe_file(path, rows)
