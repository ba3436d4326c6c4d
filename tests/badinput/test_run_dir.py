"""The run directory is ours alone: a directory that is not a run is never written or pruned,
clean-up touches only names the store writes, and what is read is never a silent mix.

Each case reproduces a finding of the adversarial pass (issue #16 items 1, 7, 8, 9): it failed
before the RunStore existed.
"""

from __future__ import annotations

import errno
import hashlib
import json

import pyarrow.parquet as pq
import pytest

from labelfactory.store.run import MARKER, RunStore
from tests.distributed.pipeline import invoke, set_args


def _tree(root) -> dict[str, str]:
    """Relative path -> sha256 of every file below ``root``."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def _foreign_project(root):
    """Another tool's folder with names that look like ours (Spark part files, a config, weights)."""
    (root / "ingest").mkdir(parents=True)
    (root / "ingest" / "part-00000-7f3a9c1e-c000.snappy.parquet").write_bytes(b"spark output")
    (root / "config.toml").write_text("[spark]\nexecutors = 4\n")
    (root / "_failures.parquet").write_bytes(b"theirs")
    (root / ".stats.tmp-keep").write_text("keep me")
    (root / "teacher" / "artifact").mkdir(parents=True)
    (root / "teacher" / "artifact" / "weights.bin").write_bytes(b"\x00" * 64)
    return _tree(root)


def test_a_foreign_non_empty_directory_is_refused_and_left_untouched(small_dataset, tmp_path):
    target = tmp_path / "their_project"
    before = _foreign_project(target)
    result = invoke("run", *set_args(target, small_dataset), "--until", "ingest")
    assert result.exit_code == 2, result.output
    assert "not a labelfactory run" in result.output and "fix:" in result.output
    assert _tree(target) == before, "nothing of the foreign directory may change"


def test_an_empty_run_dir_setting_is_refused(small_dataset, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("mine")
    result = invoke("run", *set_args(tmp_path / "x", small_dataset), "--set", 'run.dir=""', "--until", "ingest")
    assert result.exit_code == 2, result.output
    assert "run.dir" in result.output and "fix:" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize("how", ["is-a-file", "through-a-file"])
def test_run_dir_that_is_or_goes_through_a_file_is_a_clear_error(how, small_dataset, tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("a file")
    target = blocker if how == "is-a-file" else blocker / "run"
    result = invoke("run", *set_args(target, small_dataset), "--until", "ingest")
    assert result.exit_code == 2, result.output
    assert "fix:" in result.output and "Traceback" not in result.output
    assert blocker.read_text() == "a file"


def test_pruning_in_a_marked_run_removes_only_the_stores_own_shard_names(small_dataset, tmp_path):
    run_dir = tmp_path / "run"
    assert invoke("run", *set_args(run_dir, small_dataset, shard_size=1), "--until", "ingest").exit_code == 0
    assert (run_dir / MARKER).is_file()
    foreign = run_dir / "ingest" / "part-00000-7f3a9c1e-c000.snappy.parquet"
    foreign.write_bytes(b"not ours")
    stray_temp = run_dir / "ingest" / ".stats.tmp-keep"
    stray_temp.write_text("not ours either")
    ours = run_dir / "ingest" / ".part-00009.parquet.tmp-0123abcd"
    ours.write_bytes(b"a temp file a killed run left")
    result = invoke("run", *set_args(run_dir, small_dataset, shard_size=2), "--until", "ingest")  # repartition: prune
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (run_dir / "ingest").glob("part-*.parquet")) == [
        "part-00000-7f3a9c1e-c000.snappy.parquet", "part-00000.parquet", "part-00001.parquet"]
    assert foreign.read_bytes() == b"not ours" and stray_temp.exists()
    assert not ours.exists(), "the store's own temp names are cleaned"


def test_a_run_written_before_the_marker_is_adopted(small_dataset, tmp_path):
    run_dir = tmp_path / "run"
    assert invoke("run", *set_args(run_dir, small_dataset), "--until", "ingest").exit_code == 0
    (run_dir / MARKER).unlink()
    result = invoke("run", *set_args(run_dir, small_dataset), "--until", "ingest")
    assert result.exit_code == 0, result.output
    assert "1 reused" in result.output or "reused" in result.output
    assert (run_dir / MARKER).is_file()


def test_a_swapped_shard_with_an_edited_record_is_recomputed(small_dataset, tmp_path):
    run_dir = tmp_path / "run"
    args = set_args(run_dir, small_dataset, shard_size=2)
    assert invoke("run", *args, "--until", "ingest").exit_code == 0
    d = run_dir / "ingest"
    good = pq.read_table(d / "part-00000.parquet")
    (d / "part-00000.parquet").write_bytes((d / "part-00001.parquet").read_bytes())
    rec_path = d / "_manifest" / "00000.json"
    rec = json.loads(rec_path.read_text())
    other = json.loads((d / "_manifest" / "00001.json").read_text())
    rec["sha256"], rec["rows"] = other["sha256"], other["rows"]  # the record edited to match the swapped file
    rec_path.write_text(json.dumps(rec))
    status = invoke("status", *args)
    assert "rows of other frames" in status.output, status.output
    result = invoke("run", *args, "--until", "ingest")
    assert result.exit_code == 0 and "1 reused, 1 computed" in result.output, result.output
    assert pq.read_table(d / "part-00000.parquet")["frame_id"].to_pylist() == good["frame_id"].to_pylist()


def test_a_stage_holding_shards_of_two_configs_is_not_read_as_clean(small_dataset, tmp_path):
    run_dir = tmp_path / "run"
    args = set_args(run_dir, small_dataset, shard_size=2)
    assert invoke("run", *args, "--until", "gbs").exit_code == 0
    rec_path = run_dir / "gbs" / "_manifest" / "00001.json"
    rec = json.loads(rec_path.read_text())
    rec["key"]["config_hash"] = "f" * 64  # as a killed run of another config leaves it
    rec_path.write_text(json.dumps(rec))
    with pytest.raises(Exception, match="2 different configs"):
        RunStore(run_dir).read_table("gbs")
    report = invoke("report", "proposals", *args, "--stage", "gbs")
    assert report.exit_code != 0 and "different configs" in report.output, report.output
    shown = invoke("inspect", str(run_dir / "gbs"))
    assert shown.exit_code == 0 and shown.output.count("config hash") == 2 and "WARNING" in shown.output, shown.output


def test_a_full_disk_in_a_map_stage_is_an_error_line_and_leaves_no_visible_file(small_dataset, tmp_path, monkeypatch):
    import labelfactory.store.shards as shards

    real = shards.pq.write_table
    calls = {"n": 0}

    def full_disk(table, where, **kw):
        calls["n"] += 1
        if calls["n"] >= 2:  # the second shard hits a full disk
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(table, where, **kw)

    monkeypatch.setattr(shards.pq, "write_table", full_disk)
    run_dir = tmp_path / "run"
    result = invoke("run", *set_args(run_dir, small_dataset, shard_size=2), "--until", "ingest")
    assert result.exit_code == 1, result.output
    assert "no space left" in result.output and "fix:" in result.output and "Traceback" not in result.output
    visible = sorted(p.name for p in (run_dir / "ingest").glob("part-*.parquet"))
    recorded = sorted(f"part-{p.stem}.parquet" for p in (run_dir / "ingest" / "_manifest").glob("*.json"))
    assert visible == recorded == ["part-00000.parquet"], "every reader-visible shard has a record"
    assert not [p for p in (run_dir / "ingest").rglob(".*tmp*")], "no temp file survives"


def test_a_config_file_that_is_not_utf8_exits_2(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_bytes(b'[run]\nname = "caf\xe9"\n')
    result = invoke("config", "--config", str(cfg))
    assert result.exit_code == 2, result.output
    assert "UTF-8" in result.output and "fix:" in result.output


def test_a_garbled_failure_note_does_not_break_status(small_dataset, tmp_path):
    run_dir = tmp_path / "run"
    args = set_args(run_dir, small_dataset, shard_size=2)
    assert invoke("run", *args, "--until", "ingest").exit_code == 0
    note = run_dir / "ingest" / "_manifest" / "_failed" / "00001.json"
    note.parent.mkdir(parents=True, exist_ok=True)
    note.write_bytes(b"{not json")
    status = invoke("status", *args)
    assert status.exit_code == 0, status.output
