"""Past LiDAR sweeps (``dataset.sweeps > 1``) that are not there: one error naming the missing
files, ``dataset.sweeps`` and the fix; with ``dataset.sweeps = 1`` the same dataset reads as before."""

from __future__ import annotations

import json
import pickle
import shutil

import pytest

from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.errors import DataError
from tests.data.data_fixture_paths import NUSCENES_DEMO
from tests.data.nuscenes_table_builder import build_tables
from tests.data.sweep_tables import add_sweeps

TOKEN = "ca9a282c9e77460f8360f564131a8af5"


@pytest.fixture
def swept(tmp_path):
    built = build_tables(NUSCENES_DEMO, tmp_path / "nuscenes")
    return built, add_sweeps(built)


def _tables(built, sweeps: int):
    return make_adapter(DatasetConfig(kind="nuscenes", root=str(built.root), version=built.version, sweeps=sweeps))


def test_a_missing_sweep_file_of_the_tables_is_named(swept):
    built, _ = swept
    gone = sorted((built.root / "sweeps" / "LIDAR_TOP").glob("*.pcd.bin"))[0]
    gone.unlink()
    with pytest.raises(DataError, match="1 of the 3 past LiDAR sweep files") as err:
        _tables(built, 4).load(built.samples[1])
    assert str(gone) in err.value.message and "dataset.sweeps = 4" in err.value.message
    assert "sample_data.json" in err.value.where and "dataset.sweeps = 1" in err.value.fix
    assert _tables(built, 1).load(built.samples[1]).sweeps == ()


def test_a_truncated_sweep_file_is_named(swept):
    built, _ = swept
    bad = sorted((built.root / "sweeps" / "LIDAR_TOP").glob("*.pcd.bin"))[1]
    bad.write_bytes(bad.read_bytes()[:-3])
    with pytest.raises(DataError, match="not a positive multiple") as err:
        _tables(built, 4).load(built.samples[1])
    assert err.value.where == str(bad)


def test_a_prev_link_without_its_record_is_named(swept):
    built, tokens = swept
    path = built.table_dir / "sample_data.json"
    records = [r for r in json.loads(path.read_text()) if r["token"] != tokens[1]]
    path.write_text(json.dumps(records))
    with pytest.raises(DataError, match=f"has prev '{tokens[1]}', which is not in sample_data.json") as err:
        _tables(built, 4).load(built.samples[1])
    assert "dataset.sweeps = 1" in err.value.fix
    assert _tables(built, 2).load(built.samples[1]).sweeps  # the link before the broken one is fine


def test_missing_sweep_files_named_by_an_info_are_listed(tmp_path):
    folder = tmp_path / "demo"
    shutil.copytree(NUSCENES_DEMO, folder)
    pkl = next(folder.glob("*.pkl"))
    info = pickle.loads(pkl.read_bytes())
    names = [f"sweeps/LIDAR_TOP/n015__LIDAR_TOP__{t}.pcd.bin" for t in (1, 2, 3, 4, 5)]
    identity = [[float(i == j) for j in range(4)] for i in range(4)]
    info["data_list"][0]["lidar_sweeps"] = [{"lidar_points": {"lidar_path": n, "lidar2sensor": identity},
                                             "timestamp": 1532402927.0} for n in names]
    pkl.write_bytes(pickle.dumps(info))
    adapter = make_adapter(DatasetConfig(kind="nuscenes-info", root=str(folder), sweeps=5))
    with pytest.raises(DataError, match="4 of the 4 past LiDAR sweep files .* are missing") as err:
        adapter.load(TOKEN)
    assert all(str(folder / n) in err.value.message for n in names[:3]) and "and 1 more" in err.value.message
    assert str(pkl) in err.value.where and "dataset.sweeps = 1" in err.value.fix
    assert make_adapter(DatasetConfig(kind="nuscenes-info", root=str(folder))).load(TOKEN).sweeps == ()
