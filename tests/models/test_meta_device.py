"""The models run wherever their tensors are: forward, loss and backward of the teacher and the
student on torch's ``meta`` device (tensors without data), so any read of a value on the host in
the device path (``.item()``, ``.numpy()``, ``.tolist()``, ``int(t)``, a CPU tensor mixed in) fails
here as it would stall or break a GPU step. ``nonzero`` (a data-dependent size, a device sync on
CUDA too) is let through with torch's all-nonzero meta rule. The two matchers read the host by
design (the Hungarian cost, HPD's greedy match): their host reads are given shape-only values.
Decoding runs on the device up to its one copy to the host, in the decode module.
"""

from __future__ import annotations

import traceback

import numpy as np
import pytest
import torch
import torch.fx.experimental._config as fx_config

import labelfactory.models.hpd as hpd_module
import labelfactory.models.teacher as teacher_module
from labelfactory.models import (
    HeatmapProposals, InputSpec, StudentConfig, TeacherConfig, build_model, collate, make_sample,
)
from labelfactory.models.student_decode import detect
from labelfactory.models.teacher_decode import out_of_fold, predict
from tests.models.toy import toy_moving_scene, toy_scene, toy_teacher_batch

META = torch.device("meta")


@pytest.fixture
def meta_nonzero():
    with fx_config.patch(meta_nonzero_assume_all_nonzero=True):
        yield


@pytest.fixture
def shape_only_matchers(monkeypatch):
    """The matchers' host reads replaced by values of the right shape (meta tensors hold no data)."""
    def cost(logits, pred_boxes, query_labels, gt_boxes, gt_labels, extent, weights):
        q, g = logits.shape[0], len(gt_labels)
        return np.arange(q * g, dtype=np.float64).reshape(q, g) % 5

    monkeypatch.setattr(teacher_module, "matching_cost", cost)
    monkeypatch.setattr(hpd_module, "_host", lambda values: np.ones(tuple(values.shape), np.float32)
                        if values.is_floating_point() else np.zeros(tuple(values.shape), np.int64))


def _student_batch(cfg, proposals: bool = False):
    """A toy frame for ``cfg``; with ``time_lag``, moving boxes over sweeps with their velocities."""
    velocity = lag = None
    if cfg.time_lag:
        frame, boxes, names, velocity, points, lag = toy_moving_scene(0, frame_id="f0", n=4, sweeps=3)
    else:
        frame, boxes, names, _, points = toy_scene(0, frame_id="f0", n=4)
    teacher = None
    if proposals:
        k = cfg.hpd.k
        probs = np.full((k, cfg.num_classes), 0.5)
        teacher = HeatmapProposals.from_numpy(np.zeros((k, 2)), probs, np.zeros(k, np.int64), np.full(k, 0.5))
    return collate([make_sample(frame, InputSpec.for_student(cfg), boxes, names, velocity=velocity, points=points, lag=lag,
                                teacher_proposals=teacher)])


def _check_on_meta(model, loss, parts):
    assert loss.device == META
    assert all(v.device == META for v in parts.values() if isinstance(v, torch.Tensor))
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(g.device == META for g in grads)


def _host_copy_site(fn) -> str:
    """The labelfactory module where ``fn()`` first copies a meta tensor to the host."""
    with pytest.raises(NotImplementedError, match="meta") as err:
        fn()
    frames = [f for f in traceback.extract_tb(err.value.__traceback__) if "labelfactory" in f.filename]
    return frames[-1].filename.replace("\\", "/").rsplit("/", 1)[-1]


@pytest.mark.parametrize("lidar", [False, True])
def test_teacher_forward_loss_backward_on_meta(meta_nonzero, shape_only_matchers, lidar):
    cfg = TeacherConfig.tiny(lidar=lidar, unseen_classes=("truck",))
    model = build_model(cfg, 0).to(META)
    batch = toy_teacher_batch(cfg).to(META)
    assert batch.points.device == META and batch.images.device == META
    loss, parts = model.training_loss(batch)
    assert {"local_box", "probe_box", "global_box"} <= set(parts)
    _check_on_meta(model, loss, parts)


@pytest.mark.parametrize("hpd,velocity", [(False, False), (True, False), (False, True)])
def test_student_forward_loss_backward_on_meta(meta_nonzero, shape_only_matchers, hpd, velocity):
    cfg = StudentConfig.tiny(hpd=StudentConfig.tiny().hpd.model_copy(update={"enabled": hpd}), with_velocity=velocity,
                             time_lag=velocity)
    model = build_model(cfg, 0).to(META)
    batch = _student_batch(cfg, proposals=hpd)
    assert batch.points.shape[1] == (5 if velocity else 4)
    assert not velocity or np.isfinite(np.concatenate(batch.velocity)).all()  # the velocity targets are supervised
    loss, parts = model.training_loss(batch.to(META))
    assert ("hpd" in parts) == hpd and parts.get("hpd_matches", 1) > 0
    _check_on_meta(model, loss, parts)
    if velocity:
        assert model.box_head[-1].weight.grad.shape[0] == 10  # the velocity rows of the head are in the graph


def test_decoding_copies_to_the_host_only_in_the_decode_modules(meta_nonzero):
    cfg = TeacherConfig.tiny(lidar=True, unseen_classes=("truck",))
    teacher = build_model(cfg, 0).to(META)
    batch = toy_teacher_batch(cfg)  # on the host: the decoders move it to the model's device
    assert _host_copy_site(lambda: predict(teacher, batch)) == "teacher_decode.py"
    assert _host_copy_site(lambda: out_of_fold(teacher, batch)) == "teacher_decode.py"
    for scfg in (StudentConfig.tiny(), StudentConfig.tiny(with_velocity=True, time_lag=True)):
        student = build_model(scfg, 0).to(META)
        assert _host_copy_site(lambda: detect(student, _student_batch(scfg))) == "student_decode.py"


def test_batch_to_moves_the_tensors_once_and_keeps_the_host_targets():
    cfg = TeacherConfig.tiny(lidar=True)
    batch = toy_teacher_batch(cfg)
    moved = batch.to(META)
    for name in ("images", "intrinsics", "lidar2cam", "camera_valid", "points", "point_batch"):
        assert getattr(moved, name).device == META, name
        assert getattr(batch, name).device.type == "cpu", name  # the host batch is left as it was
    assert moved.boxes is batch.boxes and moved.local is batch.local  # numpy targets stay on the host
    same = batch.to("cpu")
    assert same.images is batch.images and same.points is batch.points  # no copy where they already are
