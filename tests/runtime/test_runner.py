"""The DAG runner: reuse, invalidation per config field, corruption, failures, LocalCluster parity."""

from __future__ import annotations

import typing

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from pydantic import BaseModel, ValidationError

from labelfactory.errors import PartialRunError, StageError
from labelfactory.runtime.runner import Runner
from labelfactory.stages import all_stages
from labelfactory.store.shards import read_stage
from tests.runtime.helpers import run_stages
from tests.tables import tables_equal

MAP_STAGES_FOR_TESTS = [n for n, s in all_stages().items() if s.sharded]


def _rows(run_dir, stage) -> pa.Table:
    tbl = read_stage(run_dir / stage)
    return tbl.sort_by([(c, "ascending") for c in tbl.column_names if pa.types.is_string(tbl.schema.field(c).type)][:2])


_run = run_stages


def test_ingest_then_everything_is_reused(make_config, tmp_path):
    cfg = make_config()
    first = _run(cfg, until="ingest")
    assert first["ingest"].computed == 3 and first["ingest"].total == 3
    frames = read_stage(tmp_path / "run" / "ingest")
    assert frames.num_rows == 12
    assert (tmp_path / "run" / "config.toml").exists() and (tmp_path / "run" / "ingest" / "_SUCCESS").exists()
    again = _run(cfg, until="ingest")
    assert again["ingest"].computed == 0 and again["ingest"].reused == 3


def test_corrupt_or_changed_shard_is_recomputed(make_config, tmp_path):
    cfg = make_config()
    _run(cfg, until="ingest")
    d = tmp_path / "run" / "ingest"
    files = sorted(d.glob("part-*.parquet"))
    before = read_stage(d)
    data = bytearray(files[1].read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte
    files[1].write_bytes(bytes(data))
    files[2].write_bytes(files[2].read_bytes()[:100])  # truncated
    res = _run(cfg, until="ingest")
    assert res["ingest"].computed == 2 and res["ingest"].reused == 1
    assert tables_equal(read_stage(d), before)


def test_force_recomputes(make_config):
    cfg = make_config()
    _run(cfg, until="ingest")
    assert _run(cfg, until="ingest", force=["ingest"])["ingest"].computed == 3


def test_shard_size_change_repartitions_without_stale_files(make_config, tmp_path):
    _run(make_config(shard_size=4), until="ingest")
    _run(make_config(shard_size=6), until="ingest")
    d = tmp_path / "run" / "ingest"
    assert len(list(d.glob("part-*.parquet"))) == 2
    assert read_stage(d).num_rows == 12


def _perturb(value, annotation) -> list:
    """Candidate different values for a config field (the test keeps the first valid one)."""
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return [c for c in typing.get_args(annotation) if c != value]
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, value - 1]
    if isinstance(value, float):
        return [value * 0.5 + 0.01, value * 0.9, value * 1.5 + 0.01] if value else [0.1, 1.0]
    if isinstance(value, str):
        return [value + "_changed"]
    if isinstance(value, (list, tuple)) and value:
        if isinstance(value[0], (int, float)) and not isinstance(value[0], bool):
            return [[v, *value[1:]] for v in _perturb(value[0], type(value[0]))]
        if isinstance(value[-1], str):
            return [[*value, value[-1]], list(value[:-1])]
    if isinstance(value, dict) and value:
        k = sorted(value)[0]
        return [{**value, k: v} for v in _perturb(value[k], type(value[k]))]
    return []


def _leaf_fields(model_type: type[BaseModel], prefix: tuple[str, ...] = ()):
    """Dotted paths of every leaf field, descending into nested sections."""
    for name, info in model_type.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            yield from _leaf_fields(ann, prefix + (name,))
        else:
            yield prefix + (name,), info


ALL_FIELDS = [(s, path, info) for s, st in all_stages().items() for path, info in _leaf_fields(st.config_type)]


@pytest.fixture(scope="module")
def full_run(tiny_dataset, tmp_path_factory):
    """Every stage run once on the tiny dataset (shared by the per-field invalidation tests)."""
    from labelfactory.config import load_config

    run_dir = tmp_path_factory.mktemp("full") / "run"
    base = [f'run.dir="{run_dir}"', "run.shard_size=6", 'dataset.kind="nuscenes"', f'dataset.root="{tiny_dataset}"',
            'dataset.version="v1.0-synthetic"']
    cfg = load_config(None, base)
    _run(cfg)
    return base


def _replace(model: BaseModel, path: tuple[str, ...], value) -> BaseModel:
    """A validated copy of ``model`` with the leaf at ``path`` set to ``value``."""
    data = model.model_dump()
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return type(model).model_validate(data)


@pytest.mark.parametrize("stage_name,path,info", ALL_FIELDS, ids=[f"{s}.{'.'.join(p)}" for s, p, _ in ALL_FIELDS])
def test_config_field_invalidates_stage_and_downstream_only(full_run, stage_name, path, info):
    from labelfactory.config import load_config

    cfg = load_config(None, full_run)
    current = getattr(cfg, stage_name)
    for p in path:
        current = getattr(current, p)
    changed = cfg.model_copy(deep=True)
    section = None
    for candidate in _perturb(current, info.annotation):
        try:
            section = _replace(getattr(changed, stage_name), path, candidate)
            break
        except ValidationError:
            continue
    if section is None:
        pytest.skip(f"no valid generic perturbation of {current!r} ({info.annotation})")
    assert section != getattr(cfg, stage_name)
    setattr(changed, stage_name, section)
    runner = Runner(changed)
    plans = runner.plan()
    affected = {stage_name, *runner.downstream(stage_name)}
    for name, ps in plans.items():
        fresh = all(p.fresh for p in ps)
        assert fresh == (name not in affected), f"{stage_name}.{'.'.join(path)} -> {name} fresh={fresh}"


def test_on_error_skip_records_bad_frame_and_continues(make_config, tmp_path, tiny_dataset):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    bad = sorted((data / "samples" / "LIDAR_TOP").glob("*.bin"))[5]
    bad.write_bytes(bad.read_bytes()[:1001])  # not a multiple of 5 float32
    cfg = make_config(f'dataset.root="{data}"', 'run.on_error="skip"')
    with pytest.raises(PartialRunError):
        _run(cfg, until="ingest")
    fails = pq.read_table(tmp_path / "run" / "_failures.parquet").to_pylist()
    assert len(fails) == 1 and fails[0]["stage"] == "ingest" and "truncated" in fails[0]["message"]
    assert bad.name in fails[0]["message"]
    assert read_stage(tmp_path / "run" / "ingest").num_rows == 11

    cfg_fail = make_config(f'dataset.root="{data}"', run_dir=tmp_path / "run2")
    with pytest.raises(StageError, match="failed on frame"):
        _run(cfg_fail, until="ingest")
    written = list((tmp_path / "run2" / "ingest").glob("part-*.parquet"))
    assert len(written) < 3, "the failing shard must not be written"


def test_local_cluster_gives_same_rows_as_serial(make_config, tmp_path):
    serial = make_config(run_dir=tmp_path / "serial")
    _run(serial)
    dask_cfg = make_config("run.workers=2", run_dir=tmp_path / "dask")
    _run(dask_cfg)
    for stage in MAP_STAGES_FOR_TESTS:
        a, b = _rows(tmp_path / "serial", stage), _rows(tmp_path / "dask", stage)
        assert a.num_rows == b.num_rows
        assert tables_equal(a, b, drop=tuple(c for c in a.column_names if c.endswith("_path"))), stage
