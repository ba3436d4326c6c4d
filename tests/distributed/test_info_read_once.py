"""A nuscenes-info ``.pkl`` is read once per run, by the driver: each source-stage task carries
the parsed entries of its frames, and the stages after ingest read the frame index, not the info.
Shown by taking the ``.pkl`` away once the driver has planned: the run still finishes, serially
and on the loopback cluster, with the rows of a run that kept it."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import pytest

from labelfactory.config import load_config
from labelfactory.runtime.runner import Runner
from labelfactory.store.shards import read_stage
from tests.data.data_fixture_paths import NUSCENES_DEMO
from tests.distributed.pipeline import SLOW_STAGE, map_stages_of
from tests.tables import tables_equal

FRAMES = 4


def info_dataset(dst: Path) -> Path:
    """The demo frame as :data:`FRAMES` info entries (own tokens, 50 ms apart) over the same files."""
    shutil.copytree(NUSCENES_DEMO, dst)
    pkl = next(dst.glob("*.pkl"))
    info = pickle.loads(pkl.read_bytes())
    first = info["data_list"][0]
    info["data_list"] = [{**first, "token": f"frame-{k}", "timestamp": float(first["timestamp"]) + 0.05 * k}
                         for k in range(FRAMES)]
    pkl.write_bytes(pickle.dumps(info))
    return dst


def _run(run_dir: Path, root: Path, remove_info: bool, scheduler: str = ""):
    cfg = load_config(None, [f'run.dir="{run_dir}"', "run.shard_size=2", 'dataset.kind="nuscenes-info"',
                             f'dataset.root="{root}"', *([f'run.scheduler="{scheduler}"'] if scheduler else [])])
    runner = Runner(cfg)
    try:
        runner.plan()  # the driver reads the info
        if remove_info:
            pkl = next(root.glob("*.pkl"))
            pkl.rename(root.parent / f"{pkl.name}.away")
        runner.run(until=SLOW_STAGE)
    finally:
        runner.close()
    return {s: read_stage(run_dir / s) for s in map_stages_of(SLOW_STAGE)}


@pytest.fixture(scope="module")
def kept(tmp_path_factory) -> dict:
    base = tmp_path_factory.mktemp("info-kept")
    return _run(base / "run", info_dataset(base / "data"), remove_info=False)


def _assert_same(got: dict, kept: dict) -> None:
    assert got["ingest"].num_rows == FRAMES
    for stage, table in got.items():  # ingest's sensor paths differ by the dataset copy
        assert tables_equal(table, kept[stage], drop=("lidar_path", "cameras") if stage == "ingest" else ()), stage


def test_serial_workers_do_not_read_the_info(kept, tmp_path):
    _assert_same(_run(tmp_path / "run", info_dataset(tmp_path / "data"), remove_info=True), kept)


def test_cluster_workers_do_not_read_the_info(cluster, kept, tmp_path):
    c, _ = cluster
    _assert_same(_run(tmp_path / "run", info_dataset(tmp_path / "data"), remove_info=True, scheduler=c.address), kept)
