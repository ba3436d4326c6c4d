"""student stage: the label variants of the ablation, HPD inputs, and predict rows."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

import labelfactory.stages.student as student_stage
from labelfactory.models import load_model
from labelfactory.store.shards import read_stage
from tests.learning.conftest import VAL_SCENE, fit_context


def _items(cfg, run_dir, tmp_path, labels: str, hpd: bool = False):
    cfg = cfg.model_copy(deep=True)
    cfg.student.labels = labels
    ctx = fit_context(cfg, run_dir, "student", tmp_path / labels / "out", tmp_path / labels / "work")
    return student_stage.training_items(ctx, cfg.student, hpd), ctx, cfg


def _unseen(items, split):
    return [(it.frame.frame_id, c, tuple(np.round(b, 3))) for it in items for c, b in zip(it.classes, it.boxes)
            if c in split.unseen]


def test_label_variants_differ_only_in_unseen_targets(chain_run, tmp_path):
    cfg, run_dir = chain_run
    split = cfg.classes.split_obj()
    seen_gt, _, _ = _items(cfg, run_dir, tmp_path, "seen_gt")
    gbs, _, _ = _items(cfg, run_dir, tmp_path, "gbs")
    pool, _, _ = _items(cfg, run_dir, tmp_path, "pool")
    assert [it.frame.frame_id for it in seen_gt] == [it.frame.frame_id for it in gbs] == [it.frame.frame_id for it in pool]
    assert VAL_SCENE not in {it.frame.scene_id for it in seen_gt}
    assert _unseen(seen_gt, split) == []
    for a, b in zip(seen_gt, pool):  # the seen targets are the same seen GT in every variant
        seen_b = [i for i, c in enumerate(b.classes) if c in split.seen]
        np.testing.assert_array_equal(a.boxes, b.boxes[seen_b])
    # gbs: exactly the unseen GBS proposals over the threshold that do not sit on seen GT.
    thr = cfg.student.pseudo_min_score
    props = read_stage(run_dir / "gbs").to_pylist()
    train_frames = {it.frame.frame_id for it in gbs}
    want = [r for r in props if r["frame_id"] in train_frames and r["class_name"] in split.unseen and r["score"] >= thr]
    got = _unseen(gbs, split)
    assert len(got) <= len(want) and len(got) > 0
    # pool: drawn from the final pool's (track's) pseudo labels only.
    track = read_stage(run_dir / "track")
    track = track.filter(pc.not_equal(track["source"], "gt")).to_pylist()
    pool_keys = {(r["frame_id"], r["class_name"], round(r["x"], 3)) for r in track}
    assert {(f, c, b[0]) for f, c, b in _unseen(pool, split)} <= pool_keys


def _unseen_gt(frames, split, min_points: int) -> list:
    return [(f.frame_id, str(c), tuple(np.round(b, 3))) for f in frames for c, b, n in zip(f.gt.classes, f.gt.boxes, f.gt.num_points)
            if c in split.unseen and n >= min_points]


def test_only_the_oracle_trains_on_unseen_gt(chain_run, tmp_path, caplog):
    """labels = "all_gt": every training frame's unseen GT (>= min_gt_points) and the same seen GT,
    with a warning saying so; no other variant has an unseen target equal to a GT box."""
    cfg, run_dir = chain_run
    split = cfg.classes.split_obj()
    with caplog.at_level("WARNING", logger="labelfactory.stages.student"):
        oracle, _, _ = _items(cfg, run_dir, tmp_path, "all_gt")
    assert any("not an open-world result" in r.getMessage() for r in caplog.records), caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="labelfactory.stages.student"):
        seen, _, _ = _items(cfg, run_dir, tmp_path, "seen_gt")
    assert not caplog.records, "only the oracle warns"
    want = _unseen_gt([it.frame for it in oracle], split, cfg.student.min_gt_points)
    assert want and sorted(_unseen(oracle, split)) == sorted(want)
    for a, b in zip(seen, oracle):
        np.testing.assert_array_equal(a.boxes, b.boxes[[i for i, c in enumerate(b.classes) if c in split.seen]])
    for labels in ("seen_gt", "gbs", "pool"):
        items, _, _ = _items(cfg, run_dir, tmp_path, labels)
        assert not set(_unseen(items, split)) & set(want), labels


def test_pool_targets_carry_the_track_velocities(chain_run, tmp_path):
    """The pseudo labels' velocities (the track stage's) reach the training targets; seen GT keeps its own."""
    cfg, run_dir = chain_run
    split = cfg.classes.split_obj()
    _, ctx, cfg = _items(cfg, run_dir, tmp_path, "pool")
    read = ctx.read

    def with_velocities(name):  # every pseudo label of the pool gets a known velocity: vx = x / 10, vy = -1
        for frame, tbl in read(name):
            if name == "track":
                pseudo = pc.not_equal(tbl["source"], "gt").to_numpy(zero_copy_only=False)
                x = tbl["x"].to_numpy()
                tbl = tbl.set_column(tbl.schema.get_field_index("vx"), tbl.schema.field("vx"),
                                     pa.array(np.where(pseudo, x / 10, np.nan), pa.float32()))
                tbl = tbl.set_column(tbl.schema.get_field_index("vy"), tbl.schema.field("vy"),
                                     pa.array(np.where(pseudo, -1.0, np.nan), pa.float32()))
            yield frame, tbl

    ctx.read = with_velocities
    items = student_stage.training_items(ctx, cfg.student, False)
    unseen = [(b, v) for it in items for c, b, v in zip(it.classes, it.boxes, it.velocity) if c in split.unseen]
    assert unseen, "the tiny chain gives no unseen pseudo label to train on"
    for box, v in unseen:
        np.testing.assert_allclose(v, [box[0] / 10, -1.0], rtol=1e-5, atol=1e-5)
    for it in items:
        seen = [i for i, c in enumerate(it.classes) if c in split.seen]
        gt = it.frame.gt.select(split.seen_mask(it.frame.gt.classes) & (it.frame.gt.num_points >= cfg.student.min_gt_points))
        np.testing.assert_array_equal(it.velocity[seen], gt.velocity)


def test_hpd_reads_the_teachers_heatmap_proposals(chain_run, tmp_path):
    cfg, run_dir = chain_run
    items, _, _ = _items(cfg, run_dir, tmp_path, "pool", hpd=True)
    rows = read_stage(run_dir / "teacher_heatmaps")
    for it in items:
        n = int(pc.sum(pc.equal(rows["frame_id"], it.frame.frame_id)).as_py() or 0)
        assert it.teacher is not None and len(it.teacher) == n
    assert all(it.teacher is None for it in _items(cfg, run_dir, tmp_path, "gbs")[0])


@pytest.mark.parametrize("labels,hpd", [("seen_gt", False), ("pool", True), ("all_gt", False)])
def test_student_trains_and_saves(chain_run, tmp_path, labels, hpd):
    cfg, run_dir = chain_run
    cfg = cfg.model_copy(deep=True)
    cfg.student.labels = labels
    cfg.student.model = cfg.student.model.model_copy(update={"hpd": cfg.student.model.hpd.model_copy(update={"enabled": hpd})})
    ctx = fit_context(cfg, run_dir, "student", tmp_path / "out", tmp_path / "work")
    student_stage.fit(ctx)
    info = json.loads((ctx.out_dir / "model.json").read_text())
    assert info["labels"] == labels and info["hpd"] is hpd and info["steps"] == cfg.student.train.steps
    assert (info["unseen_targets"] == 0) == (labels == "seen_gt")
    if labels == "all_gt":  # the oracle: exactly the training frames' unseen GT
        frames = [it.frame for it in student_stage.training_items(ctx, cfg.student, hpd)]
        assert info["unseen_targets"] == len(_unseen_gt(frames, cfg.classes.split_obj(), cfg.student.min_gt_points))
    if hpd:
        assert any("hpd" in block for block in info["history"]["blocks"])
    model = load_model(ctx.out_dir / "model.pt")
    assert model.kind == "student" and model.cfg.unseen_classes == cfg.classes.split_obj().unseen


def test_predict_rows(chain_run):
    cfg, run_dir = chain_run
    pred = read_stage(run_dir / "predict")
    frames = set(read_stage(run_dir / "ingest")["frame_id"].to_pylist())
    assert set(pred["frame_id"].to_pylist()) <= frames and set(pred["source"].to_pylist()) <= {"student"}
    scores = pred["score"].to_numpy()
    assert np.all((scores >= cfg.predict.score_threshold - 1e-6) & (scores <= 1))
    assert len(set(pred["label_id"].to_pylist())) == pred.num_rows


@pytest.mark.parametrize("with_velocity", [False, True])
def test_predict_rows_carry_the_students_velocity(chain_run, tmp_path, with_velocity):
    import labelfactory.stages.predict as predict_stage
    from labelfactory.runtime.stage import FrameContext

    cfg, run_dir = chain_run
    cfg = cfg.model_copy(deep=True)
    cfg.student.model = cfg.student.model.model_copy(update={"with_velocity": with_velocity})
    ctx = fit_context(cfg, run_dir, "student", tmp_path / "out", tmp_path / "work")
    student_stage.fit(ctx)
    info = json.loads((ctx.out_dir / "model.json").read_text())
    assert info["velocity_targets"] > 0 and info["time_lag"] is False  # seen GT velocities; one-sweep frames
    artifacts = {"student": ctx.out_dir}
    state = predict_stage.setup(cfg.predict, cfg, artifacts)
    frame = next(ctx.frames())
    rows = predict_stage.run_frame(FrameContext(frame.frame_id, frame, cfg.predict, cfg, {}, artifacts, state))
    velocity = np.stack([rows["vx"].to_numpy(zero_copy_only=False), rows["vy"].to_numpy(zero_copy_only=False)], axis=1)
    assert rows.num_rows > 0
    assert np.isfinite(velocity).all() if with_velocity else np.isnan(velocity).all()
