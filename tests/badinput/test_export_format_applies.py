"""An export format that does not apply to the run's dataset kind is refused before anything is read
or written, naming the formats that do apply (issue 13, section 1: nuScenes tables of a KITTI run)."""

from __future__ import annotations

import pytest

from labelfactory.errors import ConfigError
from labelfactory.export import check_applies, export_formats
from tests.conftest import FIXTURES
from tests.distributed.pipeline import invoke


@pytest.mark.parametrize("fmt", ["nuscenes-submission", "nuscenes-annotations"])
def test_nuscenes_formats_of_a_kitti_run_are_refused(fmt, tmp_path):
    run_dir, out = tmp_path / "run", tmp_path / "out"
    result = invoke("export", "--format", fmt, "--out", str(out), "-s", f'run.dir="{run_dir}"',
                    "-s", 'dataset.kind="kitti"', "-s", f'dataset.root="{FIXTURES / "real" / "kitti"}"')
    assert result.exit_code == 2, result.output
    assert f"format {fmt!r} does not apply to dataset kind 'kitti'" in result.output
    assert "export this run as one of kitti, mmdet3d, openpcdet" in result.output
    assert not out.exists() and not run_dir.exists()


@pytest.mark.parametrize("kind", ["nuscenes", "nuscenes-info", "synthetic"])
def test_every_format_applies_to_the_nuscenes_kinds(kind):
    for spec in export_formats().values():
        check_applies(spec, kind)


def test_a_format_for_every_kind_applies_to_any():
    with pytest.raises(ConfigError, match="does not apply to dataset kind 'folder'"):
        check_applies(export_formats()["nuscenes-submission"], "folder")
    for name in ("kitti", "mmdet3d", "openpcdet"):
        check_applies(export_formats()[name], "folder")
