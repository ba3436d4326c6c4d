"""``labelfactory export``: every registered format from a run's stage, with export.json."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from labelfactory.cli import app
from labelfactory.export import export_formats, export_stage

FORMATS = ("kitti", "nuscenes-submission", "nuscenes-annotations", "mmdet3d", "openpcdet")


def test_the_five_formats_are_registered():
    assert sorted(export_formats()) == sorted(FORMATS)


@pytest.mark.parametrize("fmt", FORMATS)
def test_export_command_writes_the_format_and_its_manifest(tiny_run, fmt):
    cfg = tiny_run[0]
    result = CliRunner().invoke(app, ["export", "--stage", "gbs", "--format", fmt, "-s", f'run.dir="{cfg.run.dir}"',
                                      "-s", f'dataset.root="{cfg.dataset.root}"', "-s", 'dataset.kind="nuscenes"',
                                      "-s", 'dataset.version="v1.0-synthetic"'])
    assert result.exit_code == 0, result.output
    out = Path(cfg.run.dir) / "export" / fmt
    info = json.loads((out / "export.json").read_text())
    assert info["format"] == fmt and info["stage"] == "gbs" and info["rows"] > 0
    assert info["rows_written"] + sum(info["rows_left_out"].values()) == info["rows"]
    assert f"rows of gbs as {fmt}" in result.output
    assert len(list(out.rglob("*"))) > 1


def test_unknown_format_and_missing_stage_are_clear_errors(tiny_run, tmp_path):
    cfg = tiny_run[0]
    args = ["-s", f'run.dir="{cfg.run.dir}"', "-s", f'dataset.root="{cfg.dataset.root}"', "-s", 'dataset.kind="nuscenes"',
            "-s", 'dataset.version="v1.0-synthetic"']
    result = CliRunner().invoke(app, ["export", "--format", "coco", *args])
    assert result.exit_code == 2 and "unknown export format 'coco'" in result.output and "openpcdet" in result.output
    result = CliRunner().invoke(app, ["export", "--format", "kitti", "--stage", "fuse", *args])
    assert result.exit_code != 0 and "run it first" in result.output
    result = CliRunner().invoke(app, ["export", "--format", "kitti", "--stage", "detect2d", *args])
    assert result.exit_code == 2 and "'detect2d' holds no 3D boxes" in result.output and "fuse" in result.output
    result = CliRunner().invoke(app, ["export", "--format", "kitti", "--stage", "fuze", *args])
    assert result.exit_code == 2 and "'fuze' is not a stage" in result.output and "predict" in result.output


def test_export_stage_into_a_chosen_folder(tiny_run, tmp_path):
    paths = export_stage(tiny_run[0], "gbs", "openpcdet", tmp_path / "out")
    assert [p.name for p in paths] == ["labelfactory_infos_gbs.pkl", "export.json"]
    assert all(p.parent == tmp_path / "out" for p in paths)
