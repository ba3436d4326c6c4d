"""experiment seeds: seeds that give no spread and an unknown report are error lines (exit 2)."""

from __future__ import annotations

import pytest

from tests.distributed.pipeline import invoke, set_args


@pytest.mark.parametrize("seeds, message", [("1", "at least two distinct seeds"), ("0,0", "at least two distinct seeds"),
                                            ("0,x", "not comma-separated integers")])
def test_bad_seeds_are_refused_naming_the_option(small_dataset, tmp_path, seeds, message):
    result = invoke("experiment", "seeds", "pool", *set_args(tmp_path / "run", small_dataset), "--seeds", seeds)
    assert result.exit_code == 2, result.output
    assert message in result.output and "--seeds 0,1,2" in result.output


def test_an_unknown_report_is_refused_naming_the_reports(small_dataset, tmp_path):
    result = invoke("experiment", "seeds", "eval", *set_args(tmp_path / "run", small_dataset), "--seeds", "0,1")
    assert result.exit_code == 2, result.output
    assert "no seed report 'eval'" in result.output and "pool, ablation" in result.output
