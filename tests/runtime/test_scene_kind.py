"""The ``scene`` stage kind: one task and one shard per scene, the scene's frames in time order;
reuse, invalidation, corruption, failures, SIGKILL resume and a LocalCluster run, like ``map``.

The stages under test are plugins (tests/runtime/scene_stages.py) registered through
``LABELFACTORY_STAGE_MODULES``, so this also tests plugin registration end to end.
"""

from __future__ import annotations


import pyarrow.compute as pc
import pytest

from labelfactory.errors import PartialRunError, StageError
from labelfactory.stages import PLUGIN_ENV, all_stages
from labelfactory.store.manifest import read_records
from labelfactory.store.run import scene_shard_name
from labelfactory.store.shards import read_stage
from tests.runtime.helpers import run_stages
from tests.tables import tables_equal

PLUGIN = "tests.runtime.scene_stages"


@pytest.fixture(autouse=True)
def _plugin(monkeypatch):
    monkeypatch.setenv(PLUGIN_ENV, PLUGIN)


_run = run_stages


def _scenes(run_dir) -> dict[str, list[str]]:
    frames = read_stage(run_dir / "ingest").sort_by([("scene_id", "ascending"), ("timestamp", "ascending")])
    out: dict[str, list[str]] = {}
    for f, s in zip(frames["frame_id"].to_pylist(), frames["scene_id"].to_pylist()):
        out.setdefault(s, []).append(f)
    return out


def test_plugin_stages_join_the_dag_after_their_inputs():
    stages = list(all_stages())
    assert stages.index("ingest") < stages.index("scene_order") < stages.index("scene_echo")
    assert all_stages()["scene_order"].kind == "scene"


def test_one_shard_per_scene_with_its_frames_in_time_order(make_config, tmp_path):
    cfg = make_config(shard_size=3)  # frame groups of 3, scenes of 4: some scenes span two groups
    res = _run(cfg, until="scene_echo")
    run_dir = tmp_path / "run"
    scenes = _scenes(run_dir)
    assert len(scenes) == 3 and res["scene_order"].computed == 3
    records = read_records(run_dir / "scene_order")
    assert set(records) == {scene_shard_name(s) for s in scenes}
    for scene, frames in scenes.items():
        rec = records[scene_shard_name(scene)]
        assert rec.frames == frames, "a scene task gets the scene's frames in time order"
        rows = read_stage(run_dir / "scene_order").filter(pc.equal(read_stage(run_dir / "scene_order")["scene_id"], scene))
        assert rows["frame_id"].to_pylist() == frames
        assert rows["position"].to_pylist() == list(range(len(frames)))
        assert set(rows["scene_frames"].to_pylist()) == {len(frames)}
    # the map stage downstream sees, per frame group, exactly the scene rows of its frames
    echo = read_stage(run_dir / "scene_echo").sort_by("frame_id")
    order = read_stage(run_dir / "scene_order").sort_by("frame_id")
    assert tables_equal(echo, order)
    assert (run_dir / "scene_order" / "_SUCCESS").exists()


def test_reuse_and_config_change_invalidate_exactly_the_scene_stage_and_downstream(make_config):
    cfg = make_config()
    _run(cfg, until="scene_echo")
    again = _run(cfg, until="scene_echo")
    assert again["scene_order"].computed == 0 and again["scene_order"].reused == 3
    assert again["scene_echo"].computed == 0
    changed = _run(make_config("scene_order.salt=5"), until="scene_echo")
    assert changed["ingest"].computed == 0
    assert changed["scene_order"].computed == 3 and changed["scene_echo"].computed == 3


def test_corrupt_scene_shard_is_recomputed_alone(make_config, tmp_path):
    cfg = make_config()
    _run(cfg, until="scene_echo")
    d = tmp_path / "run" / "scene_order"
    before = read_stage(d)
    victim = sorted(d.glob("part-scene-*.parquet"))[1]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    res = _run(cfg, until="scene_echo")
    assert res["scene_order"].computed == 1 and res["scene_order"].reused == 2
    assert tables_equal(read_stage(d), before)


def test_failing_scene_fails_its_frames_and_skip_completes_the_rest(make_config, tmp_path):
    cfg = make_config()
    _run(cfg, until="ingest")
    bad = sorted(_scenes(tmp_path / "run"))[0]
    with pytest.raises(StageError, match="scene is marked bad"):
        _run(make_config(f'scene_order.fail_scene="{bad}"'), until="scene_order")
    with pytest.raises(PartialRunError):
        _run(make_config(f'scene_order.fail_scene="{bad}"', 'run.on_error="skip"'), until="scene_echo")
    rows = read_stage(tmp_path / "run" / "scene_echo")
    assert bad not in set(rows["scene_id"].to_pylist()) and rows.num_rows == 12 - len(_scenes(tmp_path / "run")[bad])
    rec = read_records(tmp_path / "run" / "scene_order")[scene_shard_name(bad)]
    assert sorted(f["frame_id"] for f in rec.failed) == sorted(_scenes(tmp_path / "run")[bad])


def test_local_cluster_gives_the_same_scene_rows_as_serial(make_config, tmp_path):
    _run(make_config(run_dir=tmp_path / "serial"), until="scene_echo")
    _run(make_config("run.workers=2", run_dir=tmp_path / "dask"), until="scene_echo")
    for stage in ("scene_order", "scene_echo"):
        a = read_stage(tmp_path / "serial" / stage).sort_by("frame_id")
        b = read_stage(tmp_path / "dask" / stage).sort_by("frame_id")
        assert tables_equal(a, b), stage


@pytest.mark.slow
def test_sigkill_mid_scene_stage_then_resume_matches_uninterrupted(make_config, tiny_dataset, tmp_path, monkeypatch):
    import tomli_w

    from tests.distributed.faults import PLAN_ENV, Faults, kill_then_resume

    _run(make_config(run_dir=tmp_path / "ref"), until="scene_order")
    reference = read_stage(tmp_path / "ref" / "scene_order")
    cfg = tmp_path / "run.toml"
    cfg.write_text(tomli_w.dumps({"run": {"dir": str(tmp_path / "killed"), "shard_size": 4},
                                  "dataset": {"kind": "nuscenes", "root": str(tiny_dataset), "version": "v1.0-synthetic"}}))
    faults = Faults(tmp_path / "plan.json", tmp_path / "faults")
    faults.plan("scene_order", "slow", seconds=0.3)
    monkeypatch.setenv(PLAN_ENV, str(faults.plan_path))
    stage_dir = tmp_path / "killed" / "scene_order"
    done, stderr = kill_then_resume(["run", "--config", str(cfg), "--until", "scene_order"], stage_dir, faults, 3)
    assert f"scene_order: 3 shard(s), {done} reused, {3 - done} computed" in stderr
    assert tables_equal(read_stage(stage_dir), reference)
    assert not [p for p in stage_dir.rglob(".*")], "no temp files may survive"
