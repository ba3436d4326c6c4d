"""The track stage: the fused pool refined per scene. Unit checks on hand-built scenes (seen GT and
one-frame scenes pass through), then the runtime on the tiny dataset: one shard per scene,
provenance, a LocalCluster run equal to the serial one, and SIGKILL mid-stage then resume."""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from labelfactory.config import load_config
from labelfactory.data.frame import Frame
from labelfactory.runtime.runner import Runner
from labelfactory.runtime.stage import SceneContext
from labelfactory.schemas import LABELS, TRACKED_LABELS
from labelfactory.schemas.codecs import labels_table
from labelfactory.store.manifest import read_records
from labelfactory.store.run import scene_shard_name
from labelfactory.store.shards import read_stage
from stages import track
from tests.distributed.pipeline import overrides, set_args
from tests.stages.helpers import camera
from tests.tables import tables_equal


def _frames(tmp_path, n: int, scene: str = "s0") -> list[Frame]:
    """``n`` frames 0.5 s apart of an ego driving along +x at 5 m/s, each with a truck's returns at
    (20 + 3 t, 4) in the global frame."""
    out = []
    for k in range(n):
        pose = np.eye(4)
        pose[0, 3] = 2.5 * k
        truck = np.array([20 + 1.5 * k - 2.5 * k, 4.0, 1.5])
        pts = (truck + np.random.default_rng(k).uniform(-1, 1, (40, 3)) * [3.0, 1.0, 1.0]).astype(np.float32)
        path = tmp_path / f"{scene}-{k}.bin"
        np.c_[pts, np.zeros(40, np.float32)].astype(np.float32).tofile(path)
        out.append(Frame(f"{scene}f{k}", scene, 500_000 * k, str(path), "kitti_bin", (camera(),), ego2global=pose))
    return out


def _fuse_rows(frames: list[Frame], flip: bool = True) -> pa.Table:
    parts = []
    for k, f in enumerate(frames):
        truck = [20 + 1.5 * k - 2.5 * k, 4.0, 1.5, 8.0, 2.5, 3.0, np.pi if flip else 0.0]
        parts.append(labels_table(f.frame_id, np.array([truck]), ["truck"], np.array([0.6]), "local",
                                  [f"pool:{f.frame_id}:0"], [[f"{f.frame_id}:gbs0"]]))
        parts.append(labels_table(f.frame_id, np.array([[5.0, -3.0, 0.8, 4.5, 1.9, 1.6, 0.3]]), ["car"], np.array([1.0]),
                                  "gt", [f"gt:{f.frame_id}:g0"], [[f"{f.frame_id}:g0"]]))
    return pa.concat_tables(parts)


def _context(frames, fuse, *overrides) -> SceneContext:
    cfg = load_config(None, list(overrides))
    return SceneContext(frames[0].scene_id, frames, cfg.track, cfg, {"fuse": fuse}, {})


def _labels_part(t: pa.Table) -> pa.Table:
    return t.select(LABELS.names).cast(LABELS)


def test_scene_rows_refined_and_seen_gt_passed_through(tmp_path):
    frames = _frames(tmp_path, 8)  # 10.5 m of travel: more than the truck's length, so it moves
    fuse = _fuse_rows(frames)
    out = track.track_run_scene(_context(frames, fuse))
    assert out.schema.equals(TRACKED_LABELS)
    gt = out.filter(pc.equal(out["source"], "gt"))
    assert tables_equal(_labels_part(gt), fuse.filter(pc.equal(fuse["source"], "gt")))
    assert set(gt["track_id"].to_pylist()) == {""} and set(map(len, gt["track_changed"].to_pylist())) == {0}
    pseudo = out.filter(pc.equal(out["source"], "local"))
    assert set(pseudo["track_id"].to_pylist()) == {"s0:0"}
    assert np.allclose(pseudo["yaw"].to_numpy(), 0.0, atol=0.1), "the truck drives +x: motion turns the heading back"
    assert np.allclose(pseudo["vx"].to_numpy(), 3.0, atol=0.3), "3 m/s along +x, in the lidar frame"
    assert out["frame_id"].to_pylist() == sorted(out["frame_id"].to_pylist(), key=lambda f: int(f[3:]))


def test_one_frame_scene_and_disabled_stage_pass_through(tmp_path, caplog, monkeypatch):
    monkeypatch.setattr(track, "_NOTED", set())
    frames = _frames(tmp_path, 1, scene="")
    fuse = _fuse_rows(frames)
    with caplog.at_level(logging.WARNING, logger=track.__name__):
        out = track.track_run_scene(_context(frames, fuse))
        track.track_run_scene(_context(frames, fuse))
    assert tables_equal(_labels_part(out), fuse)
    assert [r.message for r in caplog.records].count(
        "track: scenes of one frame (no sequence, e.g. KITTI object frames) are passed through unchanged") == 1
    frames = _frames(tmp_path, 4)
    fuse = _fuse_rows(frames)
    out = track.track_run_scene(_context(frames, fuse, "track.enabled=false"))
    assert tables_equal(_labels_part(out), fuse) and set(out["track_id"].to_pylist()) == {""}


# --------------------------------------------------------------------------- runtime on the tiny dataset


@pytest.fixture(scope="module")
def fused(tiny_dataset, tmp_path_factory):
    """A run of the tiny dataset through fuse (fit stages at two optimizer steps)."""
    base = tmp_path_factory.mktemp("track-base")
    runner = Runner(load_config(None, overrides(base / "run", tiny_dataset)))
    try:
        runner.run(until="fuse")
    finally:
        runner.close()
    return base / "run"


def _copy(fused, dest):
    shutil.copytree(fused, dest)
    return dest


def _run_track(run_dir, dataset, *extra):
    runner = Runner(load_config(None, overrides(run_dir, dataset) + list(extra)))
    try:
        return {r.stage: r for r in runner.run(until="track")}
    finally:
        runner.close()


def test_one_shard_per_scene_rows_keep_their_provenance(fused, tiny_dataset, tmp_path):
    run = _copy(fused, tmp_path / "run")
    res = _run_track(run, tiny_dataset)
    assert res["fuse"].computed == 0 and res["track"].computed == 3
    frames = read_stage(run / "ingest")
    scenes = set(frames["scene_id"].to_pylist())
    assert set(read_records(run / "track")) == {scene_shard_name(s) for s in scenes}
    out, fuse = read_stage(run / "track"), read_stage(run / "fuse")
    gt = out.filter(pc.equal(out["source"], "gt")).sort_by("label_id")
    assert tables_equal(_labels_part(gt), fuse.filter(pc.equal(fuse["source"], "gt")).sort_by("label_id"))
    fuse_ids = set(fuse["label_id"].to_pylist())
    for row in out.filter(pc.not_equal(out["source"], "gt")).to_pylist():
        if row["source"] == "track":
            assert row["track_changed"] == ["added"] and set(row["parents"]) <= fuse_ids
        else:
            assert row["label_id"] in fuse_ids
        assert row["track_id"].split(":")[0] in scenes


@pytest.mark.distributed
def test_local_cluster_gives_the_serial_rows(fused, tiny_dataset, tmp_path):
    serial = _copy(fused, tmp_path / "serial")
    dask = _copy(fused, tmp_path / "dask")
    _run_track(serial, tiny_dataset)
    _run_track(dask, tiny_dataset, "run.workers=2")
    assert tables_equal(read_stage(serial / "track").sort_by("label_id"), read_stage(dask / "track").sort_by("label_id"))


@pytest.mark.slow
def test_sigkill_mid_track_then_resume_matches_uninterrupted(fused, tiny_dataset, tmp_path, monkeypatch):
    from tests.distributed.faults import PLAN_ENV, Faults, kill_then_resume

    reference = _copy(fused, tmp_path / "ref")
    _run_track(reference, tiny_dataset)
    killed = _copy(fused, tmp_path / "killed")
    faults = Faults(tmp_path / "plan.json", tmp_path / "faults")
    faults.plan("track", "slow", seconds=1.0)
    monkeypatch.setenv(PLAN_ENV, str(faults.plan_path))
    stage_dir = killed / "track"
    done, stderr = kill_then_resume(["run", "--until", "track", *set_args(killed, tiny_dataset)], stage_dir, faults, 3)
    assert f"track: 3 shard(s), {done} reused, {3 - done} computed" in stderr
    assert tables_equal(read_stage(stage_dir), read_stage(reference / "track"))
    assert not [p for p in stage_dir.rglob(".*")], "no temp files may survive"
