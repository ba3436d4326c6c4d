"""Bad configuration through ``labelfactory run``: unknown keys and class names stop the run
before anything is written, with a message naming the key and a fix that works."""

from __future__ import annotations

import re

import pytest

from tests.distributed.pipeline import invoke, set_args


def test_unknown_key_exits_2_naming_it(small_dataset, tmp_path):
    result = invoke("run", *set_args(tmp_path / "run", small_dataset), "--set", "gbs.no_such_knob=1")
    assert result.exit_code == 2, result.output
    assert "gbs.no_such_knob: unknown key" in result.output and "fix:" in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "run").exists()


def test_unknown_class_name_in_the_split_is_refused(small_dataset, tmp_path):
    result = invoke("run", *set_args(tmp_path / "run", small_dataset), "--set", 'classes.split="custom"',
                    "--set", 'classes.seen=["car", "hovercraft"]', "--set", 'classes.unseen=["truck"]')
    assert result.exit_code != 0, result.output
    assert "hovercraft" in result.output and "fix:" in result.output and "pedestrian" in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "run").exists()


def test_the_fix_a_config_error_suggests_is_a_real_command(small_dataset, tmp_path):
    result = invoke("run", *set_args(tmp_path / "run", small_dataset), "--set", "gbs.no_such_knob=1")
    command = re.search(r"`labelfactory ([^`]+)`", result.output)
    assert command is not None, result.output
    follow = invoke(*command.group(1).split())
    assert follow.exit_code == 0, follow.output


def test_a_malformed_scheduler_address_is_a_clear_error(small_dataset, tmp_path):
    address = "tcp://127.0.0.1:87x6"
    result = invoke("run", *set_args(tmp_path / "run", small_dataset), "--until", "ingest", "--scheduler", address)
    assert result.exit_code in (1, 2)
    assert isinstance(result.exception, SystemExit), f"uncaught {result.exception!r}"
    assert address in result.output and "fix:" in result.output
