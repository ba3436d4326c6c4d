"""Readers never report a stage that is not fresh for the config they are given (issue #16 item 7).

After a config key is edited (and the run not redone), ``report``, ``eval``, ``viz``, ``export`` and
the pool readers refuse with an ``error:`` naming the stale stage and the command that brings it up
to date; ``--allow-stale`` reads it anyway and says so on a ``warning:`` line. The same config reads
without a word. Before the freshness check each of these exited 0 over the old shards.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from tests.distributed.pipeline import invoke, set_args

#: the 2 synthetic scenes: one trains, one is held out (the pool readers measure on it)
HOLDOUT = "holdout.val_fraction=0.5"
FIX = "labelfactory run -c <config> --until"


@pytest.fixture(scope="module")
def fused_run(small_dataset, tmp_path_factory):
    """A finished run of the small dataset through fuse: its folder ``dir`` and CLI ``args``."""
    run_dir = tmp_path_factory.mktemp("stale") / "run"
    args = [*set_args(run_dir, small_dataset, shard_size=2), "--set", HOLDOUT]
    result = invoke("run", *args, "--until", "fuse")
    assert result.exit_code == 0, result.output
    return SimpleNamespace(dir=run_dir, args=args)


READERS = {
    "report": ("report", "proposals", "--stage", "gbs"),
    "eval": ("eval", "--stage", "gbs"),
    "viz": ("viz", "--stage", "gbs", "--frames", "1", "--no-cameras"),
    "export": ("export", "--format", "openpcdet", "--stage", "gbs"),
}


def _out(tmp_path, reader: str) -> tuple[str, ...]:
    return ("--out", str(tmp_path / reader))


@pytest.mark.parametrize("reader", READERS)
def test_a_reader_of_the_same_config_reads_without_a_warning(reader, fused_run, tmp_path):
    result = invoke(*READERS[reader], *fused_run.args, *_out(tmp_path, reader))
    assert result.exit_code == 0, result.output
    assert "warning:" not in result.output and "not fresh" not in result.output, result.output
    assert any((tmp_path / reader).iterdir())


@pytest.mark.parametrize("reader", READERS)
def test_a_reader_refuses_a_stage_made_with_another_config(reader, fused_run, tmp_path):
    result = invoke(*READERS[reader], *fused_run.args, "--set", "gbs.score_threshold=0.2", *_out(tmp_path, reader))
    assert result.exit_code == 1, result.output
    assert "error:" in result.output and "Traceback" not in result.output
    assert "stage gbs is not fresh for this config" in result.output and "gbs shard(s) made with config" in result.output
    assert f"{FIX} gbs" in result.output and "--allow-stale" in result.output
    assert not (tmp_path / reader).exists(), "nothing is written from a stale stage"


@pytest.mark.parametrize("reader", READERS)
def test_allow_stale_reads_the_old_shards_and_says_so(reader, fused_run, tmp_path):
    result = invoke(*READERS[reader], *fused_run.args, "--set", "gbs.score_threshold=0.2", "--allow-stale",
                    *_out(tmp_path, reader))
    assert result.exit_code == 0, result.output
    assert "warning: reading gbs shards made with config " in result.output, result.output
    assert ", the current config is " in result.output
    assert any((tmp_path / reader).iterdir())


def test_an_edited_upstream_key_makes_the_read_stage_stale_naming_the_upstream_stage(fused_run, tmp_path):
    result = invoke(*READERS["report"], *fused_run.args, "--set", "detect2d.min_score=0.3", *_out(tmp_path, "report"))
    assert result.exit_code == 1, result.output
    assert "stage gbs is not fresh" in result.output and "detect2d shard(s) made with config" in result.output
    assert f"{FIX} gbs" in result.output


def test_the_pool_reports_refuse_a_stale_teacher(fused_run, tmp_path):
    stale = ("--set", "teacher.train.steps=3")
    pool = invoke("report", "pool", *fused_run.args, *stale, "--out", str(tmp_path / "pool"))
    assert pool.exit_code == 1, pool.output
    assert "stages refine, fuse are not fresh" in pool.output and "gbs" not in pool.output.split("not fresh")[0] and "the teacher artifact made with config" in pool.output
    assert f"{FIX} fuse" in pool.output
    fresh = invoke("report", "pool", *fused_run.args, "--out", str(tmp_path / "pool"))
    assert fresh.exit_code == 0 and "warning:" not in fresh.output, fresh.output
    anyway = invoke("report", "pool", *fused_run.args, *stale, "--allow-stale", "--out", str(tmp_path / "pool2"))
    assert anyway.exit_code == 0, anyway.output
    assert "warning: reading teacher artifacts made with config" in anyway.output


def test_the_heldout_report_refuses_a_stale_stage(fused_run, tmp_path):
    result = invoke("report", "heldout", *fused_run.args, "--set", "fuse.min_score=0.9", "--out", str(tmp_path / "h"))
    assert result.exit_code == 1, result.output
    assert "fuse shard(s) made with config" in result.output and f"{FIX} fuse" in result.output
    fresh = invoke("report", "heldout", *fused_run.args, "--out", str(tmp_path / "h"))
    assert fresh.exit_code == 0 and "warning:" not in fresh.output, fresh.output


def test_a_shard_rerun_upstream_makes_the_read_stage_stale(small_dataset, tmp_path):
    """detect2d redone for the new config, gbs not: gbs was computed from other detections."""
    args = set_args(tmp_path / "run", small_dataset, shard_size=2)
    assert invoke("run", *args, "--until", "gbs").exit_code == 0
    edited = (*args, "--set", "detect2d.min_score=0.3")
    assert invoke("detect2d", *edited).exit_code == 0
    result = invoke(*READERS["eval"], *edited, "--out", str(tmp_path / "eval"))
    assert result.exit_code == 1, result.output
    assert "2 of 2 gbs shard(s) computed from other upstream output" in result.output, result.output
    assert f"{FIX} gbs" in result.output


def test_inspect_shows_each_config_hash_with_its_shard_count(fused_run, tmp_path):
    import json
    import shutil

    run_dir = fused_run.dir
    shown = invoke("inspect", str(run_dir / "gbs"))
    assert shown.exit_code == 0 and shown.output.count("config hash") == 1 and ": 2 shard(s)" in shown.output, shown.output
    copy = tmp_path / "gbs"
    shutil.copytree(run_dir / "gbs", copy)
    rec = json.loads((copy / "_manifest" / "00001.json").read_text())
    rec["key"]["config_hash"] = "e" * 64
    (copy / "_manifest" / "00001.json").write_text(json.dumps(rec))
    shown = invoke("inspect", str(copy))
    assert shown.output.count(": 1 shard(s)") == 2 and "eeeeeeeeeeeeeeee" in shown.output, shown.output


def test_a_shard_that_failed_is_named_as_failed_not_read_around(small_dataset, tmp_path):
    """A gbs shard failed as a whole (its failure note, no shard): the reader says so instead of
    reporting the other shard alone."""
    import json

    run_dir = tmp_path / "run"
    args = set_args(run_dir, small_dataset, shard_size=2)
    assert invoke("run", *args, "--until", "gbs").exit_code == 0
    (run_dir / "gbs" / "part-00001.parquet").unlink()
    (run_dir / "gbs" / "_manifest" / "00001.json").unlink()
    note = run_dir / "gbs" / "_manifest" / "_failed" / "00001.json"
    note.parent.mkdir(parents=True, exist_ok=True)
    note.write_text(json.dumps({"frame_id": "", "error": "MemoryError", "message": "out of memory", "time": 0}))
    result = invoke(*READERS["report"], *args, "--out", str(tmp_path / "report"))
    assert result.exit_code == 1, result.output
    assert "1 of 2 gbs shard(s): failed (_failures.parquet says why)" in result.output, result.output
    anyway = invoke(*READERS["report"], *args, "--allow-stale", "--out", str(tmp_path / "report"))
    assert anyway.exit_code == 0 and "warning: reading gbs, which is not fresh" in anyway.output, anyway.output
