"""The run directory: the one module that knows its layout.

::

    <run>/
      .labelfactory-run          marker: {"format": 1, "name": ...}; written when the directory is created
      .lock                      flock held by the driver while it runs
      config.toml                the effective config of the last run
      _failures.parquet          every failed frame / shard of every stage (schemas.FAILURES)
      _interrupted.json          the stage a signal stopped, until a later run finishes
      <stage>/
        part-<shard>.parquet     a map/scene/source shard (reader-visible)
        _manifest/<shard>.json   its record (store.manifest.ShardRecord)
        _manifest/_failed/<shard>.json   a shard that failed as a whole
        _manifest.json           human-readable summary of the current shards
        _SUCCESS                 written when the stage finished
        artifact/                a fit stage's artifact (swapped in atomically)
        _work/<key>/             a fit stage's resume checkpoints for one cache key
      reports/<name>/            reports and evaluations
      viz/                       QA images (BEV and camera PNGs)
      <experiment>/<variant>/    a nested run per experiment variant (e.g. ablation/c_pool)

A directory is only ever written, pruned or cleaned when it carries the marker (or is created
empty by the store). Clean-up touches only names the store itself writes: shards
``part-<shard>.parquet`` with a shard id of :func:`shard_name` or :func:`scene_shard_name`, and
temp names ``.<name>.tmp-<8 hex>`` (see :mod:`labelfactory.store.atomic`).
"""

from __future__ import annotations

import datetime as dt
import fcntl
import json
import os
import re
import shutil
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from labelfactory.errors import ConfigError, SchemaError, StageError
from labelfactory.store.atomic import (TEMP_PATTERN, atomic_path, file_sha256, free_bytes, fsync_dir, out_of_space, temp_name,
                                       write_bytes_atomic)
from labelfactory.store.manifest import MANIFEST_DIR, ShardKey, ShardRecord, read_record, read_records, write_record, write_summary
from labelfactory.store.shards import SHARD_PREFIX, SHARD_SUFFIX, footer_rows, read_shard, shard_filename, write_shard

MARKER = ".labelfactory-run"
MARKER_FORMAT = 1
ARTIFACT = "artifact"
REPORTS = "reports"
VIZ = "viz"
FAILURES_FILE = "_failures.parquet"
SUCCESS = "_SUCCESS"
INTERRUPTED = "_interrupted.json"
_SHARD_ID = re.compile(r"(\d{5}|scene-[A-Za-z0-9_.-]+)")


def shard_name(index: int) -> str:
    """The id of the ``index``-th frame-group shard."""
    return f"{index:05d}"


def scene_shard_name(scene: str) -> str:
    """A file-name-safe, stable shard id for a scene (its id sanitised, plus a short hash)."""
    import hashlib

    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", scene)[:48].strip(".") or "scene"
    return f"scene-{safe}-{hashlib.sha256(scene.encode()).hexdigest()[:8]}"


def is_shard_file(name: str) -> bool:
    """Is ``name`` a shard file name the store writes (``part-<shard id>.parquet``)?"""
    if not (name.startswith(SHARD_PREFIX) and name.endswith(SHARD_SUFFIX)):
        return False
    return _SHARD_ID.fullmatch(name[len(SHARD_PREFIX):-len(SHARD_SUFFIX)]) is not None


def artifact_hash(path: Path) -> str:
    """Content hash of an artifact directory (relative names + file hashes, sorted)."""
    from labelfactory.config import canonical_hash

    entries = [[str(f.relative_to(path)), file_sha256(f)] for f in sorted(p for p in Path(path).rglob("*") if p.is_file())]
    return canonical_hash(entries)


@contextmanager
def _storage_errors(where: Path) -> Iterator[None]:
    """A full disk (or quota) while writing becomes a clear error naming the place and the fix."""
    try:
        yield
    except OSError as exc:
        if out_of_space(exc):
            raise StageError(f"no space left on the device while writing ({free_bytes(where) / 2**20:.0f} MB free)",
                             where=where,
                             fix="free space there and rerun the same command: finished shards are kept") from None
        raise


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


class RunStore:
    """Reads and writes one run directory. Cheap to build (nothing touches the disk until used);
    picklable by its path, so workers build their own."""

    def __init__(self, root: str | Path):
        if str(root) == "":
            raise ConfigError("run.dir is empty", where="run.dir",
                              fix='name a folder for the run, e.g. run.dir = "runs/<name>"')
        self.root = Path(root).resolve()

    def __repr__(self) -> str:
        return f"RunStore({str(self.root)!r})"

    # ------------------------------------------------------------------ the directory itself
    @property
    def marked(self) -> bool:
        return (self.root / MARKER).is_file()

    def _looks_like_legacy_run(self) -> bool:
        """A run written before the marker existed: a config.toml and stage summaries we wrote."""
        if not (self.root / "config.toml").is_file():
            return False
        for summary in self.root.glob(f"*/{MANIFEST_DIR}.json"):
            try:
                if "stage" in json.loads(summary.read_text()):
                    return True
            except (OSError, ValueError):
                continue
        return False

    def create(self, name: str = "") -> None:
        """Make sure the directory is a run: create it (or adopt an empty one) and mark it; refuse a
        non-empty directory that is not a run."""
        if self.root.exists() and not self.root.is_dir():
            raise ConfigError("run.dir is a file, not a directory", where=self.root,
                              fix="point run.dir at a new or existing run directory")
        if self.marked:
            return
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except (FileExistsError, NotADirectoryError):
            raise ConfigError("run.dir goes through a file", where=self.root,
                              fix="point run.dir at a directory path") from None
        if any(self.root.iterdir()) and not self._looks_like_legacy_run():
            raise ConfigError("run.dir is a non-empty directory that is not a labelfactory run "
                              f"(it has no {MARKER} marker); refusing to write into it", where=self.root,
                              fix="choose a new or empty folder for run.dir (a run directory is created and "
                                  "marked by labelfactory)")
        write_bytes_atomic(self.root / MARKER, json.dumps({"format": MARKER_FORMAT, "name": name}).encode())

    def require_run(self) -> None:
        """Refuse to modify a directory that is not a marked run."""
        if not self.marked:
            raise StageError("not a labelfactory run directory", where=self.root,
                             fix="run `labelfactory run` with this run.dir first")

    @contextmanager
    def lock(self) -> Iterator[None]:
        """Exclusive use of the run by one driver (an flock on ``.lock``)."""
        with open(self.root / ".lock", "w") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise StageError("another labelfactory run is using this run directory", where=self.root,
                                 fix="wait for it to finish, or use another run.dir") from None
            yield

    def write_config(self, text: str) -> None:
        with _storage_errors(self.root / "config.toml"):
            write_bytes_atomic(self.root / "config.toml", text.encode())

    @property
    def failures_path(self) -> Path:
        """``_failures.parquet``: every failed frame and shard of the run."""
        return self.root / FAILURES_FILE

    def reports_dir(self, name: str) -> Path:
        return self.root / REPORTS / name

    def viz_dir(self) -> Path:
        return self.root / VIZ

    # ------------------------------------------------------------------ stages and shards
    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def shard_path(self, stage: str, shard: str) -> Path:
        return self.stage_dir(stage) / shard_filename(shard)

    def record(self, stage: str, shard: str) -> ShardRecord | None:
        return read_record(self.stage_dir(stage), shard)

    def records(self, stage: str) -> dict[str, ShardRecord]:
        return read_records(self.stage_dir(stage))

    def recorded_frames(self, stage: str) -> list[str]:
        """Frame ids of ``stage``'s finished shards (recorded and renamed into place) in shard order,
        each once, from the records' frame lists (no shard is opened); empty when none is."""
        d = self.stage_dir(stage)
        frames = (f for _, rec in sorted(self.records(stage).items()) if (d / rec.file).is_file() for f in rec.frames)
        return list(dict.fromkeys(frames))

    def finished_shards(self, stage: str) -> int:
        """Shards of ``stage`` recorded and renamed into place (a kill between a shard's record and
        its rename leaves a record without a file: not finished, recomputed on the next run)."""
        d = self.stage_dir(stage)
        return sum((d / r.file).is_file() for r in self.records(stage).values())

    def has_output(self, stage: str) -> bool:
        d = self.stage_dir(stage)
        return d.is_dir() and (any(is_shard_file(p.name) for p in d.iterdir()) or (d / ARTIFACT).is_dir())

    def write_shard(self, stage: str, shard: str, table: pa.Table, schema: pa.Schema, metadata: dict[str, str],
                    record: ShardRecord) -> ShardRecord:
        """Write a shard and its record; ``record`` gets rows/file/sha256.

        Order: the shard under a hidden temp name, then its record, then the rename. So a file under a
        reader-visible name always has a record (a crash before the rename leaves a record whose file
        is missing or stale: the planner recomputes it), and a full disk leaves no file behind."""
        final = self.shard_path(stage, shard)
        tmp = temp_name(final)
        try:
            with _storage_errors(final):
                final.parent.mkdir(parents=True, exist_ok=True)
                rows, sha = write_shard(table, tmp, schema, metadata)
                record.rows, record.file, record.sha256 = rows, shard_filename(shard), sha
                write_record(self.stage_dir(stage), record)
                os.replace(tmp, final)
                fsync_dir(final.parent)
        finally:
            tmp.unlink(missing_ok=True)
        return record

    def write_record(self, stage: str, record: ShardRecord) -> None:
        write_record(self.stage_dir(stage), record)

    def write_summary(self, stage: str, version: str, config_hash: str, shards: list[str]) -> None:
        write_summary(self.stage_dir(stage), stage, version, config_hash, shards)

    def read_shard(self, stage: str, shard: str, schema: pa.Schema | None = None) -> pa.Table:
        rec = self.record(stage, shard)
        path = self.stage_dir(stage) / (rec.file if rec is not None else shard_filename(shard))
        return read_shard(path, schema, stage=stage)

    def config_hashes(self, stage: str) -> dict[str, int]:
        """Config hash -> number of recorded shards of ``stage`` written under it."""
        out: dict[str, int] = {}
        for r in self.records(stage).values():
            out[r.key.config_hash] = out.get(r.key.config_hash, 0) + 1
        return out

    def refuse_mixed(self, stage: str) -> None:
        """A :class:`StageError` when the shards of ``stage`` were written under more than one config
        or stage version (a run of another config was interrupted over this one)."""
        keys = {(r.key.stage_version, r.key.config_hash) for r in self.records(stage).values()}
        if len(keys) > 1:
            counts = ", ".join(f"{h[:12]}: {n}" for h, n in sorted(self.config_hashes(stage).items()))
            raise StageError(f"stage {stage} holds shards of {len(keys)} different configs or versions "
                             f"(config hash: shards = {counts})", where=self.stage_dir(stage),
                             fix=f"finish the run of the config you want to read: labelfactory run -c <config> --until {stage}")

    def read_table(self, stage: str, columns: list[str] | None = None) -> pa.Table:
        """Every recorded shard of ``stage`` as one table, in shard order. Clear errors when the stage
        has not run, and when its shards were written under more than one config or stage version
        (a run of another config was interrupted over this one): a mix is never read as clean."""
        d = self.stage_dir(stage)
        recs = self.records(stage)
        files = [d / r.file for _, r in sorted(recs.items()) if (d / r.file).is_file()]
        if not files:
            raise StageError(f"stage {stage} has no output in this run", where=d,
                             fix=f"run it first: labelfactory run --until {stage}")
        self.refuse_mixed(stage)
        return pa.concat_tables([pq.read_table(f, columns=columns) for f in files], promote_options="default")

    @staticmethod
    def _changed(recorded: ShardKey, key: ShardKey) -> str:
        """Which part of a cache key differs, first the stage version, then the config."""
        if recorded.stage_version != key.stage_version:
            return "stage version changed"
        if recorded.config_hash != key.config_hash:
            return "config changed"
        return "inputs changed"

    def shard_is_fresh(self, stage: str, shard: str, key: ShardKey, frames: list[str]) -> tuple[bool, str]:
        """Is the recorded shard reusable for ``key`` and ``frames``? Returns (fresh, reason). Beyond
        the key, the file must have the recorded sha256 and row count, and hold rows of the
        recorded frames only (a shard swapped in with an edited record is caught)."""
        rec = self.record(stage, shard)
        if rec is None:
            return False, "missing"
        if not rec.key.matches(key):
            return False, self._changed(rec.key, key)
        if rec.frames != frames:
            return False, "frames changed"
        path = self.stage_dir(stage) / rec.file
        if not path.exists():
            return False, "file missing"
        try:
            if file_sha256(path) != rec.sha256:
                return False, "file changed on disk"
            if footer_rows(path) != rec.rows:
                return False, "row count mismatch"
            if rec.rows and "frame_id" in pq.read_schema(path).names:
                if not set(pq.read_table(path, columns=["frame_id"])["frame_id"].to_pylist()) <= set(rec.frames):
                    return False, "rows of other frames"
        except (SchemaError, OSError, pa.ArrowInvalid):
            return False, "file unreadable"
        return True, "fresh"

    def mark_success(self, stage: str) -> None:
        write_bytes_atomic(self.stage_dir(stage) / SUCCESS, f"{time.time()}\n".encode())

    # ------------------------------------------------------------------ fit artifacts
    def artifact_dir(self, stage: str) -> Path:
        return self.stage_dir(stage) / ARTIFACT

    @staticmethod
    def _work_name(key: ShardKey) -> str:
        from labelfactory.config import canonical_hash

        return canonical_hash(key.__dict__)[:16]

    def work_dir(self, stage: str, key: ShardKey) -> Path:
        """A fit stage's resume folder for one cache key (survives crashes; created here)."""
        path = self.stage_dir(stage) / "_work" / self._work_name(key)
        path.mkdir(parents=True, exist_ok=True)
        return path

    @contextmanager
    def new_artifact(self, stage: str) -> Iterator[Path]:
        """Yield an empty temp folder; when the block returns it replaces ``<stage>/artifact``
        atomically (rename), otherwise it is removed and the old artifact stays."""
        d = self.stage_dir(stage)
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / f".{ARTIFACT}.tmp-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            yield tmp
            final = d / ARTIFACT
            old = d / f".{ARTIFACT}.old-{uuid.uuid4().hex[:8]}"
            if final.exists():
                os.replace(final, old)
            os.replace(tmp, final)
            if old.exists():
                shutil.rmtree(old)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp)

    def artifact_fingerprint(self, stage: str) -> str | None:
        rec = self.record(stage, ARTIFACT)
        return rec.sha256 if rec is not None else None

    def record_artifact(self, stage: str, key: ShardKey, seconds: float) -> ShardRecord:
        rec = ShardRecord(stage=stage, shard=ARTIFACT, key=key, frames=[], rows=0, file=ARTIFACT,
                          sha256=artifact_hash(self.artifact_dir(stage)), seconds=seconds)
        write_record(self.stage_dir(stage), rec)
        return rec

    def artifact_is_fresh(self, stage: str, key: ShardKey) -> tuple[bool, str]:
        rec = self.record(stage, ARTIFACT)
        if rec is None:
            return False, "missing"
        if not rec.key.matches(key):
            return False, self._changed(rec.key, key)
        art = self.artifact_dir(stage)
        if not art.is_dir() or artifact_hash(art) != rec.sha256:
            return False, "artifact changed on disk"
        return True, "fresh"

    def read_artifact_info(self, stage: str) -> dict:
        """``<stage>/artifact/model.json``, or a clear error when the stage has not run."""
        path = self.artifact_dir(stage) / "model.json"
        if not path.is_file():
            raise StageError(f"stage {stage} has no artifact in this run", where=path.parent,
                             fix=f"run it first: labelfactory run --until {stage}")
        return json.loads(path.read_text())

    # ------------------------------------------------------------------ interruptions
    def mark_interrupted(self, stage: str, signal_name: str) -> None:
        """Note that a run stopped on a signal while ``stage`` ran (shown by ``status``)."""
        write_bytes_atomic(self.root / INTERRUPTED, json.dumps({"stage": stage, "signal": signal_name,
                                                                  "time": time.time()}).encode())

    def clear_interrupted(self) -> None:
        (self.root / INTERRUPTED).unlink(missing_ok=True)

    def interrupted(self) -> dict | None:
        """``{stage, signal, time}`` of the last interruption not followed by a finished run, or None."""
        try:
            info = json.loads((self.root / INTERRUPTED).read_text())
            return info if isinstance(info, dict) else None
        except (OSError, ValueError):
            return None

    def latest_checkpoint_step(self, stage: str) -> int | None:
        """The step of the newest resume checkpoint of a fit stage (any cache key), or None."""
        steps = [int(m.group(1)) for p in (self.stage_dir(stage) / "_work").glob("*/ckpt-*.pt")
                 if (m := re.fullmatch(r"ckpt-(\d+)\.pt", p.name))]
        return max(steps) if steps else None

    # ------------------------------------------------------------------ failures
    def _failure_path(self, stage: str, shard: str) -> Path:
        return self.stage_dir(stage) / MANIFEST_DIR / "_failed" / f"{shard}.json"

    def write_shard_failure(self, stage: str, shard: str, info: dict) -> None:
        write_bytes_atomic(self._failure_path(stage, shard), json.dumps({**info, "time": time.time()}).encode())

    def clear_shard_failure(self, stage: str, shard: str) -> None:
        self._failure_path(stage, shard).unlink(missing_ok=True)

    def shard_failures(self, stage: str) -> list[dict]:
        """Shards of ``stage`` that failed as a whole: ``{shard, frame_id, error, message, time}``; a
        garbled note is reported as such (error ``UnreadableFailureNote``, its message the fix)
        rather than raising."""
        out = []
        for path in sorted((self.stage_dir(stage) / MANIFEST_DIR / "_failed").glob("*.json")):
            try:
                info = json.loads(path.read_text())
                if not isinstance(info, dict):
                    raise ValueError("not an object")
                when = float(info.get("time", 0) or 0)
            except (OSError, ValueError, TypeError) as exc:
                info, when = {"error": "UnreadableFailureNote",
                              "message": f"{path}: {exc} (fix: delete this file and rerun the same command: the shard is "
                                         "recomputed when it is not fresh)"}, 0.0
            out.append({"shard": path.stem, "frame_id": str(info.get("frame_id", "")), "error": str(info.get("error", "")),
                        "message": str(info.get("message", "")), "time": when})
        return out

    def failed_frames(self, stage: str) -> int:
        """Frames of ``stage``'s current shards that failed in that stage (upstream failures excluded)."""
        return sum(sum(f.get("error") != "UpstreamFailed" for f in rec.failed) for rec in self.records(stage).values())

    def write_failures(self, stages: list[str]) -> None:
        """Rewrite ``_failures.parquet`` from the records and failed-shard notes of ``stages``."""
        from labelfactory.schemas import FAILURES

        def iso(t: float) -> str:
            return dt.datetime.fromtimestamp(t, dt.UTC).isoformat()

        rows = []
        for name in stages:
            for rec in self.records(name).values():
                rows += [{"stage": name, "shard": rec.shard, "frame_id": f.get("frame_id", ""), "error": f.get("error", ""),
                          "message": f.get("message", ""), "time": iso(rec.created)} for f in rec.failed]
            rows += [{**f, "stage": name, "time": iso(f["time"])} for f in self.shard_failures(name)]
        path = self.failures_path
        if not rows:
            path.unlink(missing_ok=True)
            return
        with atomic_path(path) as tmp:
            pq.write_table(pa.Table.from_pylist(rows, schema=FAILURES), tmp)

    # ------------------------------------------------------------------ housekeeping
    def remove_stale_temps(self, stage: str) -> None:
        """Temp files and folders a killed earlier run left in ``stage`` (the caller holds the lock,
        so none is in use). Only names of :data:`TEMP_PATTERN` are touched."""
        d = self.stage_dir(stage)
        for folder in (d, d / MANIFEST_DIR, d / MANIFEST_DIR / "_failed"):
            if folder.is_dir():
                for p in folder.iterdir():
                    if TEMP_PATTERN.fullmatch(p.name):
                        _remove(p)
        work = d / "_work"
        if work.is_dir():
            for key_dir in work.iterdir():
                for p in key_dir.iterdir() if key_dir.is_dir() else ():
                    if TEMP_PATTERN.fullmatch(p.name):
                        _remove(p)

    def prune(self, stage: str, keep: list[str]) -> None:
        """Remove shards (and their records) of an earlier partition that ``keep`` does not name."""
        self.require_run()
        d = self.stage_dir(stage)
        if not d.is_dir():
            return
        keep_files = {shard_filename(s) for s in keep}
        for path in d.iterdir():
            if is_shard_file(path.name) and path.name not in keep_files:
                path.unlink()
                (d / MANIFEST_DIR / f"{path.name[len(SHARD_PREFIX):-len(SHARD_SUFFIX)]}.json").unlink(missing_ok=True)

    def prune_work(self, stage: str, key: ShardKey) -> None:
        """Remove resume folders of ``stage`` for cache keys other than ``key``."""
        self.require_run()
        work = self.stage_dir(stage) / "_work"
        if not work.is_dir():
            return
        current = self._work_name(key)
        for p in work.iterdir():
            if p.is_dir() and p.name != current and re.fullmatch(r"[0-9a-f]{16}", p.name):
                shutil.rmtree(p)

    # ------------------------------------------------------------------ sharing between runs
    def experiment_store(self, experiment: str, variant: str) -> "RunStore":
        """The run of one variant of an experiment, nested in this run (``<run>/<experiment>/<variant>``)."""
        return RunStore(self.root / experiment / variant)

    def share_stage(self, other: "RunStore", stage: str) -> None:
        """Make ``stage`` of this run a hard-linked copy of ``other``'s (shards, records, artifact),
        so the runner finds it fresh without recomputing or copying bytes. Records name files
        relative to their stage directory, so they stay valid. A stage ``other`` lacks is removed here."""
        self.create()
        src, dst = other.stage_dir(stage), self.stage_dir(stage)
        if dst.exists():
            shutil.rmtree(dst)
        if not src.is_dir():
            return
        shutil.copytree(src, dst, copy_function=os.link,
                        ignore=lambda d, names: [n for n in names if TEMP_PATTERN.fullmatch(n) or n == "_work"])
