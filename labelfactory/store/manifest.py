"""Manifest records: one JSON file per shard under ``<stage>/_manifest/``.

A record holds the cache key of the shard (stage version, canonical config hash, upstream
fingerprints, frame list hash) plus what was produced (rows, file sha256, failed frames). Each
task writes its own record atomically right after its shard, so concurrent workers never contend
and a killed driver loses nothing that finished.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from labelfactory.store.atomic import write_bytes_atomic

MANIFEST_DIR = "_manifest"
#: The fields of each entry of a record's ``failed`` list.
FAILED_FIELDS: tuple[str, ...] = ("frame_id", "error", "message")


@dataclass
class ShardKey:
    """What a shard's content depends on."""

    stage_version: str
    config_hash: str
    inputs: dict[str, str]  # upstream stage -> fingerprint (file sha256 / artifact hash / dataset hash)

    def matches(self, other: "ShardKey") -> bool:
        return asdict(self) == asdict(other)


@dataclass
class ShardRecord:
    stage: str
    shard: str
    key: ShardKey
    frames: list[str]
    rows: int
    file: str  # relative to the stage directory
    sha256: str
    failed: list[dict] = field(default_factory=list)  # {frame_id, error, message}
    created: float = field(default_factory=time.time)
    seconds: float = 0.0

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "ShardRecord":
        """The record of ``text``; ``ValueError`` when it is not a record, e.g. a ``failed`` entry that
        is not ``{frame_id, error, message}`` strings (the shard is then recomputed, like any
        unreadable record)."""
        data = json.loads(text)
        data["key"] = ShardKey(**data["key"])
        failed = data.get("failed", [])
        if not isinstance(failed, list) or not all(
                isinstance(f, dict) and all(isinstance(f.get(k), str) for k in FAILED_FIELDS) for f in failed):
            raise ValueError(f"malformed failed entries (each must hold {', '.join(FAILED_FIELDS)} strings)")
        return cls(**data)


def record_path(stage_dir: Path, shard: str) -> Path:
    return Path(stage_dir) / MANIFEST_DIR / f"{shard}.json"


def write_record(stage_dir: Path, record: ShardRecord) -> None:
    write_bytes_atomic(record_path(stage_dir, record.shard), record.to_json().encode())


def read_record(stage_dir: Path, shard: str) -> ShardRecord | None:
    """The record of ``shard`` or None when absent or unreadable (then the shard is recomputed)."""
    path = record_path(stage_dir, shard)
    try:
        return ShardRecord.from_json(path.read_text())
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None


def read_records(stage_dir: Path) -> dict[str, ShardRecord]:
    out = {}
    for path in sorted((Path(stage_dir) / MANIFEST_DIR).glob("*.json")):
        rec = read_record(stage_dir, path.stem)
        if rec is not None:
            out[rec.shard] = rec
    return out


def write_summary(stage_dir: Path, stage: str, version: str, config_hash: str, shards: list[str]) -> None:
    """``_manifest.json``: a human-readable summary of the stage's current shards."""
    records = [read_record(stage_dir, s) for s in shards]
    summary = {
        "stage": stage,
        "stage_version": version,
        "config_hash": config_hash,
        "shards": {r.shard: {"rows": r.rows, "sha256": r.sha256, "file": r.file, "failed": len(r.failed),
                             "inputs": r.key.inputs} for r in records if r is not None},
        "rows": sum(r.rows for r in records if r is not None),
    }
    write_bytes_atomic(Path(stage_dir) / "_manifest.json", json.dumps(summary, indent=1, sort_keys=True).encode())
