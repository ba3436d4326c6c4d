"""CenterPoint-style student: shapes, targets, overfitting, decoding, velocity masking and learning,
the time-lag channel, HPD."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labelfactory.classes import CLASS_INDEX
from labelfactory.geometry.iou import bev_iou
from labelfactory.models import HPDConfig, InputSpec, StudentConfig, TrainConfig, build_model, collate, detect, make_sample, train
from labelfactory.models.heatmap import build_center_targets
from labelfactory.models.hpd import extract_proposals
from tests.models.toy import overfit, toy_moving_scene, toy_scene

CFG = StudentConfig.tiny()
C = CFG.num_classes


def sample(seed, cfg=CFG, velocity=None, proposals=None, n=4):
    frame, boxes, names, _, points = toy_scene(seed, frame_id=f"f{seed}", n=n)
    return make_sample(frame, InputSpec.for_student(cfg), boxes, names, velocity=velocity, points=points,
                       teacher_proposals=proposals)


def test_forward_shapes():
    model = build_model(StudentConfig.tiny(with_velocity=True), 0)
    out = model(collate([sample(0), sample(1)]))
    assert out.heatmap_logits.shape == (2, C, 32, 32)
    assert out.box_code.shape == (2, 10, 32, 32)
    assert build_model(CFG, 0)(collate([sample(0)])).box_code.shape[1] == 8


def test_overfits_and_detects_the_training_boxes():
    s = sample(0)
    model, batch, history = overfit(CFG, s, steps=150, lr=1e-2)
    losses = [h["loss"] for h in history]
    assert np.mean(losses[-3:]) < 0.1 * np.mean(losses[:3])
    det = detect(model, batch)[0]
    assert det.boxes.shape[1] == 7 and np.all(np.diff(det.scores) <= 0) and len(det) <= CFG.max_detections
    # At least 3 of the 4 boxes are recovered by a detection of their class (robust across seeds).
    found = [bev_iou(box[None], det.boxes[det.labels == label]).max(initial=0.0) > 0.5 for box, label in zip(s.boxes, s.labels)]
    assert sum(found) >= 3


def test_unknown_velocity_is_not_supervised():
    cfg = StudentConfig.tiny(with_velocity=True)
    model = build_model(cfg, 0)
    batch = collate([sample(0, cfg)])  # no velocity: all NaN
    loss, _ = model.training_loss(batch)
    loss.backward()
    vel_grad = model.box_head[-1].weight.grad[8:10]
    assert vel_grad.abs().sum() == 0 and model.box_head[-1].weight.grad[:8].abs().sum() > 0
    model.zero_grad()
    known = collate([sample(0, cfg, velocity=np.tile([1.0, -2.0], (4, 1)))])
    model.training_loss(known)[0].backward()
    assert model.box_head[-1].weight.grad[8:10].abs().sum() > 0
    assert np.isfinite(detect(model, known)[0].velocity).all()


def moving_batch(cfg, seeds=(0, 1)):
    """Toy frames of boxes moving at constant velocity, 5 sweeps 0.1 s apart, with their velocities."""
    samples = []
    for seed in seeds:
        frame, boxes, names, velocity, points, lag = toy_moving_scene(seed, frame_id=f"m{seed}", sweeps=5, dt=0.1)
        samples.append(make_sample(frame, InputSpec.for_student(cfg), boxes, names, velocity=velocity, points=points, lag=lag))
    return collate(samples)


def velocity_error(model, batch) -> float:
    """Mean |predicted - true| velocity (m/s) read at every box's centre cell."""
    with torch.no_grad():
        code = model(batch).box_code
    errors = []
    for i, (boxes, labels, velocity) in enumerate(zip(batch.boxes, batch.labels, batch.velocity)):
        t = build_center_targets(boxes, labels, model.grid, model.cfg.num_classes, velocity=velocity, with_velocity=True)
        pred = code[i].reshape(code.shape[1], -1)[8:10, t.ind].T.numpy()
        errors.append(np.linalg.norm(pred - velocity[t.keep], axis=1))
    return float(np.mean(np.concatenate(errors)))


def test_velocity_head_learns_constant_velocity_from_the_sweeps():
    cfg = StudentConfig.tiny(with_velocity=True, time_lag=True, reg_weight=1.0, velocity_code_weight=1.0)
    batch = moving_batch(cfg)
    model = build_model(cfg, 0)
    untrained = velocity_error(model, batch)
    train(model, [batch], TrainConfig(steps=150, lr=1e-2, warmup_steps=5))
    trained = velocity_error(model, batch)
    assert untrained > 2.0  # speeds up to 6 m/s per axis: an untrained head is far off
    assert trained < 0.6 * untrained, (untrained, trained)


def test_time_lag_reaches_the_pillar_features():
    cfg = StudentConfig.tiny(with_velocity=True, time_lag=True)
    model = build_model(cfg, 0)
    frame, _, _, _, points, lag = toy_moving_scene(0, frame_id="m0", sweeps=5, dt=0.1)
    batch = collate([make_sample(frame, InputSpec.for_student(cfg), points=points, lag=lag)])
    no_lag = collate([make_sample(frame, InputSpec.for_student(cfg), points=points, lag=np.zeros_like(lag))])
    assert batch.points.shape[1] == 5 and torch.equal(batch.points[:, :4], no_lag.points[:, :4])
    with torch.no_grad():
        assert not torch.allclose(model(batch).box_code, model(no_lag).box_code)  # the lag changes what the pillars see
    plain = build_model(StudentConfig.tiny(with_velocity=True), 0)
    with pytest.raises(ValueError, match="point columns"):
        plain(batch)
    with pytest.raises(ValueError, match="point columns"):
        model(collate([sample(0)]))


def test_unseen_classification_weight():
    cfg = StudentConfig.tiny(unseen_classes=("truck",), unseen_cls_weight=0.25)
    model = build_model(cfg, 0)
    assert model.class_weight[CLASS_INDEX["truck"]] == 0.25 and model.class_weight.sum() == C - 0.75
    batch = collate([sample(0)])
    base = build_model(CFG, 0)
    assert model.training_loss(batch)[1]["heatmap"] < base.training_loss(batch)[1]["heatmap"]


def test_hpd_joins_the_loss_after_warmup():
    teacher_hm = torch.zeros(1, C, 32, 32)
    s = sample(0)
    # Teacher proposals exactly at the GT centres (confidence 0.9), as a frozen teacher would give.
    for box, label in zip(s.boxes, s.labels):
        cx, cy = np.floor(CFG.grid.world_to_cell(box[:2])).astype(int)
        teacher_hm[0, label, cy, cx] = 0.9
    proposals = extract_proposals(teacher_hm, CFG.grid, k=8)[0]
    cfg = StudentConfig.tiny(hpd=HPDConfig(enabled=True, warmup_steps=3, k=64, radius=40.0))
    model = build_model(cfg, 0)
    batch = collate([sample(0, cfg, proposals=proposals)])
    _, before = model.training_loss(batch, step=2)
    loss, after = model.training_loss(batch, step=3)
    assert "hpd" not in before and after["hpd"] > 0 and after["hpd_matches"] >= 1
    loss.backward()
    assert torch.isfinite(loss)
