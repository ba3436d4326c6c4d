"""The research configs under ``configs/`` load, and the multi-sweep novel4 differs from novel4
only where it says it does (the same keyframes, read with their past sweeps; a velocity head)."""

from __future__ import annotations

import pytest

from labelfactory.config import config_to_dict, load_config
from tests.conftest import REPO

CONFIGS = sorted((REPO / "configs").glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_research_config_loads(path):
    cfg = load_config(str(path))
    assert cfg.run.dir


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def test_the_multi_sweep_novel4_changes_only_sweeps_velocity_and_where_it_runs():
    base = _flat(config_to_dict(load_config(str(REPO / "configs" / "novel4.toml"))))
    sweeps = _flat(config_to_dict(load_config(str(REPO / "configs" / "novel4-sweeps.toml"))))
    changed = {k for k in base.keys() | sweeps.keys() if base.get(k) != sweeps.get(k)}
    assert changed == {"run.name", "run.dir", "dataset.root", "dataset.sweeps", "dataset.synth.lidar_sweeps",
                       "student.model.with_velocity"}, changed
    assert sweeps["dataset.sweeps"] == 10 and sweeps["dataset.synth.lidar_sweeps"] is True
