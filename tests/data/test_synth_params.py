"""A generated synthetic dataset is never silently reused with other generator arguments."""

from __future__ import annotations

import pytest

from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.errors import ConfigError


def test_changed_synth_params_are_refused(tmp_path):
    root = tmp_path / "syn"
    synth = {"frames": 2, "scenes": 1, "seed": 0, "width": 64, "height": 36}
    adapter = make_adapter(DatasetConfig(kind="synthetic", root=str(root), synth=synth))
    assert len(adapter.list_frames()) == 2
    assert len(make_adapter(DatasetConfig(kind="synthetic", root=str(root), synth=synth)).list_frames()) == 2
    with pytest.raises(ConfigError, match="generated with") as exc:
        make_adapter(DatasetConfig(kind="synthetic", root=str(root), synth={**synth, "seed": 1}))
    assert str(root) in str(exc.value) and "delete the folder" in str(exc.value)
