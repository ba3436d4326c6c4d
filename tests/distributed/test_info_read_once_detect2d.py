"""detect2d's ``dataset`` and ``file`` backends do not read a nuscenes-info ``.pkl`` on a worker.

The ``dataset`` backend's 2D boxes (the info's ``cam_instances``) come from the driver's adapter
of each task's frames; the ``file`` backend's coverage check takes the run's frames from ingest's
records. Shown as in :mod:`tests.distributed.test_info_read_once`: the ``.pkl`` is taken away once
the driver has planned, and the run, serial and on the loopback cluster, still gives the rows of
a run that kept it; a detections file covering too few frames is still refused, also by workers
started in another directory than the driver's.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from labelfactory.config import load_config
from labelfactory.errors import StageError
from labelfactory.runtime.runner import Runner
from labelfactory.store.shards import read_stage
from tests.distributed.test_info_read_once import FRAMES, info_dataset
from tests.tables import tables_equal


def _detect2d(run_dir: Path, root: Path, backend: list[str], remove_info: bool, scheduler: str = ""):
    """detect2d's rows of a run ``--until detect2d`` (``backend``: its ``--set`` overrides)."""
    cfg = load_config(None, [f'run.dir="{run_dir}"', "run.shard_size=2", 'dataset.kind="nuscenes-info"',
                             f'dataset.root="{root}"', *backend, *([f'run.scheduler="{scheduler}"'] if scheduler else [])])
    runner = Runner(cfg)
    pkl = next(root.glob("*.pkl"))
    try:
        runner.plan()  # the driver reads the info
        if remove_info:
            pkl.rename(root.parent / f"{pkl.name}.away")
        runner.run(until="detect2d")
    finally:
        runner.close()
    return read_stage(run_dir / "detect2d")


DATASET = ['detect2d.backend="dataset"']


def _file(path: Path, *extra: str) -> list[str]:
    return ['detect2d.backend="file"', f'detect2d.file.path="{path}"', *extra]


@pytest.fixture(scope="module")
def kept(tmp_path_factory) -> dict:
    """Reference rows of both backends with the ``.pkl`` in place, and the detections file."""
    base = tmp_path_factory.mktemp("info-kept-detect2d")
    root = info_dataset(base / "data")
    dataset = _detect2d(base / "run-dataset", root, DATASET, remove_info=False)
    assert dataset.num_rows > 0  # the demo frame's cam_instances
    dets = base / "dets.parquet"
    pq.write_table(dataset, dets)
    file = _detect2d(base / "run-file", root, _file(dets), remove_info=False)
    return {"dataset": dataset, "file": file, "dets": dets}


def _where(request, cluster_name: str) -> str:
    if cluster_name == "serial":
        return ""
    c, _ = request.getfixturevalue("cluster")
    return c.address


@pytest.mark.parametrize("where", ["serial", "cluster"])
def test_dataset_backend_workers_do_not_read_the_info(where, request, kept, tmp_path):
    """Each task's setup gets the driver's adapter: with the ``.pkl`` gone, detect2d still gives the same rows."""
    got = _detect2d(tmp_path / "run", info_dataset(tmp_path / "data"), DATASET, True, _where(request, where))
    assert tables_equal(got, kept["dataset"])


@pytest.mark.parametrize("where", ["serial", "cluster"])
def test_file_backend_workers_do_not_read_the_info(where, request, kept, tmp_path):
    got = _detect2d(tmp_path / "run", info_dataset(tmp_path / "data"), _file(kept["dets"]), True, _where(request, where))
    assert tables_equal(got, kept["file"])


@pytest.mark.parametrize("where", ["serial", "cluster"])
def test_file_backend_coverage_is_checked_without_the_info(where, request, kept, tmp_path):
    """One of the 4 frames is under the default 50 %: refused though no worker can read the ``.pkl``."""
    t = pq.read_table(kept["dets"])
    first = t["frame_id"][0].as_py()
    one = tmp_path / "one.parquet"
    pq.write_table(t.filter(pc.equal(t["frame_id"], first)), one)
    with pytest.raises(StageError) as err:
        _detect2d(tmp_path / "run", info_dataset(tmp_path / "data"), _file(one), True, _where(request, where))
    assert f"matches 1 of the run's {FRAMES} frames ({first})" in err.value.message


def test_file_backend_coverage_is_checked_on_workers_in_another_directory(request, kept, tmp_path, monkeypatch):
    """A relative ``run.dir`` means the driver's directory: the workers (started elsewhere) check the
    detections against the run's recorded frames as the driver resolved the run directory."""
    t = pq.read_table(kept["dets"])
    one = tmp_path / "one.parquet"
    pq.write_table(t.filter(pc.equal(t["frame_id"], t["frame_id"][0].as_py())), one)
    data = info_dataset(tmp_path / "data")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(StageError, match=f"matches 1 of the run's {FRAMES} frames"):
        _detect2d(Path("relative-run"), data, _file(one), True, _where(request, "cluster"))


def test_recorded_frames_are_those_of_finished_shards_once(tmp_path):
    from labelfactory.store.manifest import ShardKey, ShardRecord, write_record
    from labelfactory.store.run import RunStore

    store = RunStore(tmp_path)
    d = store.stage_dir("ingest")
    d.mkdir(parents=True)
    key = ShardKey(stage_version="1", config_hash="c", inputs={})
    for shard, frames, exists in (("00000", ["a", "b"], True), ("00001", ["b", "c"], True), ("00002", ["d"], False)):
        rec = ShardRecord(stage="ingest", shard=shard, key=key, frames=frames, rows=len(frames),
                          file=f"part-{shard}.parquet", sha256="")
        write_record(d, rec)
        if exists:
            (d / rec.file).write_bytes(b"")
    assert store.recorded_frames("ingest") == ["a", "b", "c"]  # 00002's file never landed


def test_only_a_backend_that_reads_the_adapter_ships_it():
    """detect2d's tasks carry the driver's adapter for the ``dataset`` backend only (the others read the frame index)."""
    from labelfactory.stages import all_stages
    from labelfactory.stages.detect2d import Detect2DConfig

    stage = all_stages()["detect2d"]
    assert stage.reads_adapter_of(Detect2DConfig(backend="dataset"))
    assert not any(stage.reads_adapter_of(Detect2DConfig(backend=b)) for b in ("simulated", "file"))
    assert all_stages()["ingest"].reads_adapter_of(None)
