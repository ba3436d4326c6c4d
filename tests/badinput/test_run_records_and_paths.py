"""Garbled bookkeeping and undecodable paths end in a clear line, never a traceback (issue #16 item 9).

* a shard record whose ``failed`` entries are not ``{frame_id, error, message}`` strings crashed
  ``status`` (TypeError, KeyError) and ``run`` (AttributeError, ArrowTypeError): it is now an
  unreadable record, so the shard shows stale and the next run recomputes it;
* a garbled ``_manifest/_failed/<shard>.json`` (not JSON, or a ``time`` that is not a number) is
  listed with the fix instead of raising;
* ``run.dir`` / ``dataset.root`` with bytes that are not UTF-8 (surrogate-escaped command-line
  text) crashed every command with ``UnicodeEncodeError``: now a usage error naming the key.
"""

from __future__ import annotations

import json
import os

import pytest

from tests.distributed.pipeline import invoke, set_args, status_rows

MALFORMED = {
    "a-string-entry": ["oops"],
    "no-error-field": [{"frame_id": "f"}],
    "frame-id-not-a-string": [{"frame_id": 5, "error": "E", "message": "m"}],
    "no-frame-id": [{"error": "X", "message": "m"}],
    "a-null-entry": [None],
    "not-a-list": "nope",
}


@pytest.fixture
def ingested(small_dataset, tmp_path):
    run_dir = tmp_path / "run"
    args = set_args(run_dir, small_dataset, shard_size=2)
    result = invoke("run", *args, "--until", "detect2d")
    assert result.exit_code == 0, result.output
    return run_dir, args


@pytest.mark.parametrize("case", MALFORMED)
def test_malformed_failed_entries_make_the_shard_stale_and_it_is_recomputed(case, ingested):
    run_dir, args = ingested
    path = run_dir / "ingest" / "_manifest" / "00001.json"
    rec = json.loads(path.read_text())
    rec["failed"] = MALFORMED[case]
    path.write_text(json.dumps(rec))
    status = invoke("status", *args)
    assert status.exit_code == 0, status.output
    assert status_rows(status.output)["ingest"]["stale"] == "1", status.output
    result = invoke("run", *args, "--until", "detect2d")
    assert result.exit_code == 0, result.output
    assert "ingest: 2 shard(s), 1 reused, 1 computed" in result.output, result.output
    assert json.loads(path.read_text())["failed"] == []


@pytest.mark.parametrize("note", [b"{not json", b'{"error": "E", "message": "m", "time": "yesterday"}', b"[1, 2]"],
                         ids=["not-json", "time-not-a-number", "not-an-object"])
def test_a_garbled_failure_note_is_listed_with_its_fix(note, ingested):
    run_dir, args = ingested
    path = run_dir / "ingest" / "_manifest" / "_failed" / "00001.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(note)
    status = invoke("status", *args)
    assert status.exit_code == 0, status.output
    assert "UnreadableFailureNote" in status.output and "fix: delete this file" in status.output, status.output
    result = invoke("run", *args, "--until", "detect2d")
    assert result.exit_code == 0 and "Traceback" not in result.output, result.output


@pytest.mark.parametrize("key", ["run.dir", "dataset.root"])
@pytest.mark.parametrize("command", [("run", "--until", "ingest"), ("status",), ("report", "proposals")],
                         ids=["run", "status", "report"])
def test_a_path_with_bytes_that_are_not_utf8_is_a_usage_error_naming_the_key(key, command, small_dataset, tmp_path):
    bad = os.fsdecode(os.fsencode(tmp_path) + b"/caf\xe9")
    run_dir, dataset = (bad, small_dataset) if key == "run.dir" else (tmp_path / "run", bad)
    result = invoke(*command, *set_args(run_dir, dataset))
    assert result.exit_code == 2, (result.output, result.exception)
    assert f"error: {key}: the value holds bytes that are not UTF-8 (b'" in result.output, result.output
    assert "fix: rename it to a UTF-8 name" in result.output and f"set {key} to that" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "nothing is created"
