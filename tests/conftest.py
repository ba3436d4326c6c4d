"""Shared fixtures: a tiny synthetic dataset generated once per session, run configs around it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("TYPER_USE_RICH", "0")

REPO = Path(__file__).resolve().parents[1]
FIXTURES = Path(__file__).resolve().parent / "fixtures"


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """12 synthetic frames in 3 scenes at 200x112, official nuScenes layout."""
    from labelfactory.data.synthetic import generate

    root = tmp_path_factory.mktemp("synthetic") / "tiny"
    generate(root, frames=12, scenes=3, seed=7, width=200, height=112)
    return root


@pytest.fixture
def make_config(tiny_dataset, tmp_path):
    """Build a validated run config over the tiny dataset; extra ``overrides`` as section.key=value."""
    from labelfactory.config import load_config

    def make(*overrides: str, run_dir: Path | None = None, shard_size: int = 4):
        base = [
            f'run.dir="{run_dir or tmp_path / "run"}"',
            f"run.shard_size={shard_size}",
            'dataset.kind="nuscenes"',
            f'dataset.root="{tiny_dataset}"',
            'dataset.version="v1.0-synthetic"',
        ]
        return load_config(None, base + list(overrides))

    return make
