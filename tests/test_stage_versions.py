"""The cache key cannot silently go stale: an output change without a ``Stage.version`` bump fails.

Every registered stage runs once on the tiny fixed dataset of ``tools/stage_digests.py``; each
stage's output digest is compared with ``tests/stage_versions.json``, which pins
``stage -> (version, digest)``. A stage whose digest changed while its version did not fails
with the file to bump and the command that regenerates the golden.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from labelfactory.stages import all_stages
from tests.conftest import REPO

_spec = importlib.util.spec_from_file_location("stage_digests", REPO / "tools" / "stage_digests.py")
stage_digests = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(stage_digests)

GOLDEN = json.loads(stage_digests.GOLDEN.read_text())


@pytest.fixture(scope="module")
def digests(tmp_path_factory) -> dict[str, dict[str, str]]:
    cfg = stage_digests.run_fixed(tmp_path_factory.mktemp("stage-versions"))
    return stage_digests.stage_digests(cfg)


def test_golden_covers_every_registered_stage():
    assert sorted(GOLDEN) == sorted(all_stages()), (
        f"tests/stage_versions.json pins {sorted(GOLDEN)} but the registry has {sorted(all_stages())}: "
        f"regenerate it with `{stage_digests.REGENERATE}`")


def _module_file(name: str) -> str:
    """The file that declares stage ``name`` (the module whose ``STAGE`` it is)."""
    stage = all_stages()[name]
    module = next((m for m in list(sys.modules.values()) if getattr(m, "STAGE", None) is stage), None)
    if module is None or not module.__file__:
        return f"the module of stage {name}"
    path = Path(module.__file__)
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


@pytest.mark.parametrize("name", list(all_stages()))
def test_output_change_bumps_the_stage_version(name, digests):
    got, pinned = digests[name], GOLDEN.get(name)
    if pinned is None:
        pytest.fail(f"stage {name} has no pinned digest: add it with `{stage_digests.REGENERATE}`")
    if got["version"] != pinned["version"]:
        pytest.fail(f"stage {name} is at version {got['version']!r} but tests/stage_versions.json pins "
                    f"{pinned['version']!r}: update the golden with `{stage_digests.REGENERATE}`")
    assert got["digest"] == pinned["digest"], (
        f"stage {name}'s output changed without a version bump: bump Stage.version in "
        f"{_module_file(name)} (now {got['version']!r}) and update the golden with `{stage_digests.REGENERATE}`")
