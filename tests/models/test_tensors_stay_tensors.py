"""Forward passes and losses keep tensors tensors: no ``.numpy()`` / ``.item()`` except the Hungarian
matcher reading its cost on the host; decoding (``teacher_decode``, ``student_decode``) is where
tensors become arrays."""

from __future__ import annotations

import sys

import pytest
import torch

from labelfactory.models import (
    InputSpec, StudentConfig, TeacherConfig, build_model, collate, make_sample,
)
from labelfactory.models.student_decode import detect
from labelfactory.models.teacher_decode import predict
from tests.models.toy import toy_scene, toy_teacher_batch

MATCHER = "labelfactory.models.assign"


@pytest.fixture
def host_reads(monkeypatch):
    """(calling module, method) of every ``Tensor.numpy`` / ``Tensor.item`` call."""
    calls: list[tuple[str, str]] = []
    for name in ("numpy", "item"):
        original = getattr(torch.Tensor, name)

        def spy(self, *args, _original=original, _name=name, **kwargs):
            calls.append((sys._getframe(1).f_globals.get("__name__", "?"), _name))
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, spy)
    return calls


def test_teacher_forward_and_loss_read_nothing_but_the_matcher_cost(host_reads):
    cfg = TeacherConfig.tiny(lidar=True, unseen_classes=("truck",))
    model = build_model(cfg, 0)
    batch = toy_teacher_batch(cfg)
    model(batch)
    assert host_reads == []
    loss, parts = model.training_loss(batch)
    loss.backward()
    assert {"local_box", "probe_box"} <= set(parts) and all(isinstance(v, (torch.Tensor, float)) for v in parts.values())
    assert host_reads and {module for module, _ in host_reads} == {MATCHER}  # the spy sees host reads
    host_reads.clear()
    predict(model, batch)
    assert "labelfactory.models.teacher_decode" in {module for module, _ in host_reads}


def test_student_forward_and_loss_read_nothing(host_reads):
    cfg = StudentConfig.tiny()
    model = build_model(cfg, 0)
    frame, boxes, names, _, points = toy_scene(0, frame_id="f0", n=4)
    batch = collate([make_sample(frame, InputSpec.for_student(cfg), boxes, names, points=points)])
    loss, parts = model.training_loss(batch)
    loss.backward()
    assert host_reads == [] and set(parts) == {"heatmap", "reg"}
    detect(model, batch)
    assert "labelfactory.models.student_decode" in {module for module, _ in host_reads}
