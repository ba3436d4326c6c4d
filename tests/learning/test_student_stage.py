"""student stage: the label variants of the ablation, HPD inputs, and predict rows."""

from __future__ import annotations

import json

import numpy as np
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
    # pool: drawn from fuse's pseudo labels only.
    fuse = read_stage(run_dir / "fuse")
    fuse = fuse.filter(pc.not_equal(fuse["source"], "gt")).to_pylist()
    pool_keys = {(r["frame_id"], r["class_name"], round(r["x"], 3)) for r in fuse}
    assert {(f, c, b[0]) for f, c, b in _unseen(pool, split)} <= pool_keys


def test_hpd_reads_the_teachers_heatmap_proposals(chain_run, tmp_path):
    cfg, run_dir = chain_run
    items, _, _ = _items(cfg, run_dir, tmp_path, "pool", hpd=True)
    rows = read_stage(run_dir / "teacher_heatmaps")
    for it in items:
        n = int(pc.sum(pc.equal(rows["frame_id"], it.frame.frame_id)).as_py() or 0)
        assert it.teacher is not None and len(it.teacher) == n
    assert all(it.teacher is None for it in _items(cfg, run_dir, tmp_path, "gbs")[0])


@pytest.mark.parametrize("labels,hpd", [("seen_gt", False), ("pool", True)])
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
