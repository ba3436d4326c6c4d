"""Fixtures of the dataset-adapter tests: the copied real frames (tests/fixtures/real, see its
NOTICE.md) and writable copies of them in tmp folders for the bad-input cases."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.data.data_fixture_paths import KITTI, NUSCENES_DEMO
from tests.data.nuscenes_table_builder import BuiltTables, build_tables
from tests.data.sweep_tables import add_sweeps


@pytest.fixture(scope="session")
def nuscenes_tables(tmp_path_factory) -> BuiltTables:
    """Read-only official-layout v1.0 table set built from the real demo frame (do not modify)."""
    return build_tables(NUSCENES_DEMO, tmp_path_factory.mktemp("nuscenes_tables"))


@pytest.fixture(scope="module")
def swept(tmp_path_factory) -> BuiltTables:
    """The real-calibration table set with 3 non-keyframe sweeps before the current keyframe (one per
    test module)."""
    built = build_tables(NUSCENES_DEMO, tmp_path_factory.mktemp("sweeps") / "nuscenes")
    add_sweeps(built)
    return built


@pytest.fixture
def nuscenes_tables_copy(tmp_path) -> BuiltTables:
    """A private table set a test may break."""
    return build_tables(NUSCENES_DEMO, tmp_path / "nuscenes")


@pytest.fixture
def info_copy(tmp_path) -> Path:
    """A private copy of the demo info folder."""
    dst = tmp_path / "nuscenes_demo"
    shutil.copytree(NUSCENES_DEMO, dst)
    return dst


@pytest.fixture
def kitti_copy(tmp_path) -> Path:
    """A private copy of the KITTI fixture (``<copy>/training/...``)."""
    dst = tmp_path / "kitti"
    shutil.copytree(KITTI, dst)
    return dst
