"""Seeded training loop: exact resume, corrupt checkpoints skipped, model files round-trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labelfactory.errors import StageError
from labelfactory.models import (
    InputSpec, StudentConfig, TeacherConfig, TrainConfig, build_model, collate, load_model, make_local_queries, make_sample,
    predict, save_model, train,
)
from labelfactory.models.checkpoint import list_checkpoints, load_latest_checkpoint
from labelfactory.models.train import batch_for_step, lr_factor
from tests.models.toy import toy_scene

TEACHER = TeacherConfig.tiny()
STUDENT = StudentConfig.tiny()
STEPS = TrainConfig(steps=6, lr=3e-3, warmup_steps=2, checkpoint_every=2, keep_checkpoints=3, seed=4)


def teacher_batches():
    out = []
    for seed in (0, 1):
        frame, boxes, names, images, points = toy_scene(seed, frame_id=f"f{seed}")
        local = make_local_queries(boxes + [0.3, 0, 0, 0, 0, 0, 0], names, boxes, names)
        out.append(collate([make_sample(frame, InputSpec.for_teacher(TEACHER), boxes, names, local=local, images=images,
                                        points=points)]))
    return out


def student_batches():
    out = []
    for seed in (0, 1, 2):
        frame, boxes, names, _, points = toy_scene(seed, frame_id=f"f{seed}")
        out.append(collate([make_sample(frame, InputSpec.for_student(STUDENT), boxes, names, points=points)]))
    return out


def same_weights(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path):
    batches = teacher_batches()
    full = build_model(TEACHER, 0)
    full_run = train(full, batches, STEPS)
    interrupted = build_model(TEACHER, 0)
    first = train(interrupted, batches, STEPS, work_dir=tmp_path, stop_after=3)
    assert first.steps == 3 and [s for s, _ in list_checkpoints(tmp_path)] == [3, 2]
    resumed_model = build_model(TEACHER, 123)  # a different init: everything must come from the checkpoint
    second = train(resumed_model, batches, STEPS, work_dir=tmp_path)
    assert second.resumed_from == 3 and second.steps == 6
    assert [h["loss"] for h in first.history + second.history] == [h["loss"] for h in full_run.history]
    assert same_weights(full, resumed_model)


def test_corrupt_last_checkpoint_is_skipped(tmp_path):
    batches = student_batches()
    full = build_model(STUDENT, 0)
    train(full, batches, STEPS)
    model = build_model(STUDENT, 0)
    train(model, batches, STEPS, work_dir=tmp_path, stop_after=4)
    steps = [s for s, _ in list_checkpoints(tmp_path)]
    assert steps == [4, 2]
    newest = list_checkpoints(tmp_path)[0][1]
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 3])  # a crash mid-write of a non-atomic writer
    resumed = build_model(STUDENT, 0)
    result = train(resumed, batches, STEPS, work_dir=tmp_path)
    assert result.resumed_from == 2 and len(result.history) == 4
    assert same_weights(full, resumed)


def test_checkpoints_of_another_config_are_not_used(tmp_path):
    model = build_model(STUDENT, 0)
    train(model, student_batches(), STEPS, work_dir=tmp_path, stop_after=2)
    other = build_model(StudentConfig.tiny(pillar_channels=4), 0)
    assert load_latest_checkpoint(tmp_path, other) is None
    assert train(other, student_batches(), STEPS, work_dir=tmp_path, stop_after=1).resumed_from is None


def test_same_seed_same_model_and_training():
    assert same_weights(build_model(STUDENT, 7), build_model(STUDENT, 7))
    assert not same_weights(build_model(STUDENT, 7), build_model(STUDENT, 8))
    a, b = build_model(STUDENT, 1), build_model(STUDENT, 1)
    cfg = TrainConfig(steps=3, warmup_steps=1, seed=9)
    history_a, history_b = train(a, student_batches(), cfg).history, train(b, student_batches(), cfg).history
    assert [h["loss"] for h in history_a] == [h["loss"] for h in history_b]
    assert same_weights(a, b)


def test_model_file_round_trip(tmp_path):
    teacher = build_model(TEACHER, 0)
    path = save_model(teacher, tmp_path / "teacher.pt")
    loaded = load_model(path)
    assert type(loaded).__name__ == "BEVTeacher" and loaded.cfg == TEACHER and not loaded.training
    batch = teacher_batches()[0]
    a, b = predict(teacher, batch)[0], predict(loaded, batch)[0]
    np.testing.assert_array_equal(a.refined.boxes, b.refined.boxes)
    np.testing.assert_array_equal(a.detections.scores, b.detections.scores)
    student = build_model(STUDENT, 0)
    assert load_model(save_model(student, tmp_path / "student.pt")).cfg == STUDENT


def test_model_file_errors_name_the_file(tmp_path):
    with pytest.raises(StageError, match="not found"):
        load_model(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(StageError, match="garbage.pt"):
        load_model(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(StageError, match="not a labelfactory model"):
        load_model(foreign)


def test_schedule_and_batch_order():
    cfg = TrainConfig(steps=100, warmup_steps=10, min_lr_ratio=0.1)
    assert lr_factor(0, cfg) == pytest.approx(0.1) and lr_factor(9, cfg) == pytest.approx(1.0)
    assert lr_factor(10, cfg) == pytest.approx(1.0) and lr_factor(100, cfg) == pytest.approx(0.1)
    items = list(range(5))
    epoch0 = [batch_for_step(items, s, seed=3) for s in range(5)]
    assert sorted(epoch0) == items  # each epoch visits every batch once
    assert epoch0 == [batch_for_step(items, s, seed=3) for s in range(5)]
    assert batch_for_step(lambda step: step * 2, 4, seed=0) == 8


def test_off_a_terminal_training_prints_steady_progress_lines_and_says_it_resumed(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("LABELFACTORY_PROGRESS_S", "0")  # a line per step (the interval is 30 s by default)
    batches = student_batches()
    train(build_model(STUDENT, 0), batches, STEPS, work_dir=tmp_path, stop_after=3, progress=True)
    first = capsys.readouterr().err
    assert "[student] step 1/6" in first and "[student] step 3/6" in first and "loss=" in first and "eta" in first
    train(build_model(STUDENT, 0), batches, STEPS, work_dir=tmp_path, progress=True)
    second = capsys.readouterr().err
    assert "[student] resumed from step 3 of 6" in second
    assert "[student] step 6/6 (100%)" in second
