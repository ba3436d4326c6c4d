"""teacher stage: targets from match, no unseen-GT leak, falling losses, exact resume after a kill."""

from __future__ import annotations

import dataclasses
import importlib
import json

import numpy as np
import pyarrow as pa
import pytest
import torch

import labelfactory.stages.teacher as teacher_stage
from labelfactory.classes import CLASSES, get_split
from labelfactory.models import load_model
from labelfactory.schemas import MATCHES, PROPOSALS
from labelfactory.schemas.codecs import read_boxes
from tests.learning.conftest import fit_context, link_run, run_through
from tests.stages.helpers import frame

UPSTREAM = ["ingest", "detect2d", "gbs", "discovery", "match"]


def _proposals(boxes, classes):
    rows = [{"proposal_id": f"p{i}", "frame_id": "f0", "det_id": f"d{i}", "camera": "CAM_FRONT", "class_name": c,
             **dict(zip("x y z l w h yaw".split(), b)), "score": 0.5, "score_2d": 0.9, "score_geo": 0.5, "num_points": 9,
             "method": "gbs:default"} for i, (b, c) in enumerate(zip(boxes, classes))]
    return read_boxes(pa.Table.from_pylist(rows, schema=PROPOSALS))


def _matches(pairs):
    rows = [{"frame_id": "f0", "gt_id": g, "det_id": "d", "proposal_id": p, "camera": "CAM_FRONT", "class_name": "car",
             "iou": iou} for p, g, iou in pairs]
    return pa.Table.from_pylist(rows, schema=MATCHES)


def test_local_queries_take_the_best_matched_seen_gt():
    gt_boxes = [[10, 0, 0, 4.5, 1.9, 1.6, 0], [20, 5, 0, 4.5, 1.9, 1.6, 0.3], [30, 0, 0, 7, 2.5, 3, 0]]
    fr = frame(gt_boxes, ["car", "car", "truck"])
    props = _proposals([[10.5, 0, 0, 4, 2, 1.5, 0], [21, 5, 0, 4, 2, 1.5, 0], [15, 0, 0, 4, 2, 1.5, 0], [30, 0, 0, 7, 2.5, 3, 0]],
                       ["car", "car", "car", "truck"])
    matches = _matches([("p0", "g0", 0.8), ("p1", "g0", 0.4), ("p1", "g1", 0.7), ("", "g1", 0.9)])
    q = teacher_stage.local_queries(fr, props, matches, fr.gt.select(np.array([True, True, False])))
    assert len(q) == 4  # every proposal is a query (the context refine gives the frozen teacher) ...
    assert q.matched.tolist() == [True, True, False, False]  # ... the unseen (truck) one without a target
    np.testing.assert_array_equal(q.target_boxes[0], gt_boxes[0])
    np.testing.assert_array_equal(q.target_boxes[1], gt_boxes[1])  # best IoU wins
    assert np.isnan(q.target_boxes[2:]).all() and q.target_labels[2:].tolist() == [-1, -1]
    assert q.labels[3] == CLASSES.index("truck")


@pytest.fixture(scope="module")
def upstream(tiny_dataset, tmp_path_factory):
    """ingest ... match of the tiny dataset (copied per test with hard links)."""
    from labelfactory.config import load_config

    from tests.learning.conftest import tiny_overrides

    run_dir = tmp_path_factory.mktemp("teacher-upstream") / "run"
    cfg = load_config(None, [f'run.dir="{run_dir}"', "run.shard_size=4", 'dataset.kind="nuscenes"',
                             f'dataset.root="{tiny_dataset}"', 'dataset.version="v1.0-synthetic"', *tiny_overrides()])
    run_through(cfg, "match")
    return run_dir


def _without_unseen_gt(fr):
    split = get_split("novel4")
    keep = np.array([split.is_seen(c) for c in fr.gt.classes], dtype=bool)
    assert not keep.all(), "the test needs frames with unseen GT"
    return dataclasses.replace(fr, gt=fr.gt.select(keep))


def _without_seen_cars(fr):
    return dataclasses.replace(fr, gt=fr.gt.select(fr.gt.classes != "car"))


def _state(path):
    return load_model(path).state_dict()


def test_unseen_gt_never_reaches_the_teacher(learning_config, upstream, tmp_path):
    cfg = learning_config(run_dir=upstream, teacher_steps=3)
    trained = {}
    for name, transform in (("all", lambda f: f), ("no_unseen", _without_unseen_gt), ("no_cars", _without_seen_cars)):
        ctx = fit_context(cfg, upstream, "teacher", tmp_path / name / "out", tmp_path / name / "work", transform)
        teacher_stage.fit(ctx)
        trained[name] = _state(ctx.out_dir / "model.pt")
    assert all(torch.equal(trained["all"][k], trained["no_unseen"][k]) for k in trained["all"])
    # The same comparison can fail: seen GT is read.
    assert not all(torch.equal(trained["all"][k], trained["no_cars"][k]) for k in trained["all"])


def test_training_targets_and_falling_losses(learning_config, upstream, tmp_path):
    cfg = learning_config(run_dir=upstream, teacher_steps=24)
    ctx = fit_context(cfg, upstream, "teacher", tmp_path / "out", tmp_path / "work")
    items = teacher_stage.training_items(ctx, cfg.teacher)
    split = cfg.classes.split_obj()
    assert {it.frame.scene_id for it in items} == {"scene-0001", "scene-0003"}  # scene-0002 is held out
    for it in items:
        assert it.boxes.shape == (len(it.classes), 7)
        gt_ids = set(it.frame.gt.ids.tolist())
        assert set(it.classes) <= set(split.seen) | set(split.unseen)
        # Every GBS box is a local query (the inference context); only seen-class ones carry a target.
        unseen_query = np.array([not split.is_seen(CLASSES[i]) for i in it.local.labels], bool)
        assert not it.local.matched[unseen_query].any()
        assert all(split.is_seen(CLASSES[i]) for i in it.local.target_labels[it.local.matched])
        assert it.local.target_boxes.shape == (len(it.local), 7) and gt_ids
    assert sum(int(it.local.matched.sum()) for it in items) > 0
    assert any(not split.is_seen(CLASSES[i]) for it in items for i in it.local.labels)
    assert any(c in split.unseen for it in items for c in it.classes)  # GBS pseudo labels join the global targets
    teacher_stage.fit(ctx)
    info = json.loads((ctx.out_dir / "model.json").read_text())
    blocks = info["history"]["blocks"]
    assert info["steps"] == 24 and info["unseen_classes"] == list(split.unseen)
    # The heatmap and local classification losses have fixed normalisers and fall steadily; the global
    # box loss is normalised by a varying number of matched queries and is noisy over a few steps.
    assert blocks[-1]["heatmap"] < 0.85 * blocks[0]["heatmap"]
    assert blocks[-1]["local_cls"] < blocks[0]["local_cls"]
    assert load_model(ctx.out_dir / "model.pt").cfg.unseen_classes == split.unseen


class Killed(RuntimeError):
    pass


def test_killed_training_resumes_to_the_uninterrupted_result(learning_config, upstream, tmp_path, monkeypatch):
    steps = 7
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    for d in (straight, killed):
        link_run(upstream, d, UPSTREAM)
    run_through(learning_config(run_dir=straight, teacher_steps=steps), "teacher")

    loop = importlib.import_module("labelfactory.models.train")  # the module; the package attribute is the function
    real_train = loop.train
    resumed_from = []

    def crash_in_step_5(*args, on_step, **kwargs):
        def hook(step, parts):
            on_step(step, parts)  # steps 3 and 4 are logged after the last checkpoint (3): the log must cope
            if step == 4:
                raise Killed("simulated crash in the 5th step")

        return real_train(*args, on_step=hook, **kwargs)

    monkeypatch.setattr(loop, "train", crash_in_step_5)
    cfg = learning_config(run_dir=killed, teacher_steps=steps)
    with pytest.raises(Killed):
        run_through(cfg, "teacher")
    assert not (killed / "teacher" / "artifact").exists()

    def spy(*args, **kwargs):
        result = real_train(*args, **kwargs)
        resumed_from.append(result.resumed_from)
        return result

    monkeypatch.setattr(loop, "train", spy)
    run_through(cfg, "teacher")
    assert resumed_from == [3]  # the last checkpoint before the crash (checkpoint_every=3)
    a, b = _state(straight / "teacher" / "artifact" / "model.pt"), _state(killed / "teacher" / "artifact" / "model.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    info_a = json.loads((straight / "teacher" / "artifact" / "model.json").read_text())
    info_b = json.loads((killed / "teacher" / "artifact" / "model.json").read_text())
    assert info_a == info_b  # the loss history survives the crash too


def test_jittered_gt_queries_are_seeded_and_matched_to_their_gt():
    gt_boxes = [[10, 0, 0, 4.5, 1.9, 1.6, 0], [20, 5, 0, 0.6, 0.6, 1.75, 1.0]]
    fr = frame(gt_boxes, ["car", "pedestrian"])
    props = _proposals([[10.5, 0, 0, 4, 2, 1.5, 0]], ["car"])
    jitter = teacher_stage.LocalJitter(copies=3)
    q = teacher_stage.local_queries(fr, props, _matches([("p0", "g0", 0.8)]), fr.gt, jitter, fr.gt, seed=1)
    assert len(q) == 1 + 2 * 3 and q.matched.all()
    np.testing.assert_array_equal(q.target_boxes[1:4], np.tile(gt_boxes[0], (3, 1)))
    assert [CLASSES[i] for i in q.labels[4:]] == ["pedestrian"] * 3
    assert not np.allclose(q.boxes[1:], q.target_boxes[1:])
    again = teacher_stage.local_queries(fr, props, _matches([("p0", "g0", 0.8)]), fr.gt, jitter, fr.gt, seed=1)
    np.testing.assert_array_equal(q.boxes, again.boxes)
    other = teacher_stage.local_queries(fr, props, _matches([("p0", "g0", 0.8)]), fr.gt, jitter, fr.gt, seed=2)
    assert not np.array_equal(q.boxes, other.boxes)
