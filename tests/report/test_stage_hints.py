"""A wrong ``--stage`` of viz / report / eval is a usage error (exit 2) that lists the valid
stages, never a hint to run the typo; an unknown ``run --until`` stage exits 2 too."""

from __future__ import annotations

import pytest

from labelfactory.report.run import box_stages
from tests.distributed.pipeline import invoke


def test_box_stages_are_the_stages_with_3d_boxes():
    assert {"gbs", "discovery", "refine", "fuse", "predict"} <= set(box_stages())
    assert not {"ingest", "detect2d", "match", "teacher", "student", "teacher_heatmaps"} & set(box_stages())


@pytest.mark.parametrize("command", [["viz"], ["report", "proposals"], ["eval"]])
@pytest.mark.parametrize("stage, why", [("fusee", "is not a stage"), ("ingest", "holds no 3D boxes")])
def test_a_wrong_stage_lists_the_valid_ones(command, stage, why, tmp_path):
    result = invoke(*command, "--stage", stage, "--set", f'run.dir="{tmp_path / "run"}"')
    assert result.exit_code == 2, result.output
    assert why in result.output and "use one of: " + ", ".join(box_stages()) in result.output
    assert f"--until {stage}" not in result.output
    assert not (tmp_path / "run").exists()


def test_an_unknown_until_stage_exits_2(tmp_path):
    result = invoke("run", "--until", "fusee", "--set", f'run.dir="{tmp_path / "run"}"')
    assert result.exit_code == 2, result.output
    assert "unknown stage 'fusee'" in result.output and "fuse" in result.output


@pytest.mark.parametrize("command", [["viz"], ["report", "proposals"], ["eval"]])
def test_the_help_lists_the_stages_that_the_command_takes(command):
    result = invoke(*command, "--help")
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert ", ".join(box_stages()) in text, text
