"""A few training steps of the tiny teacher and student reproduce pinned weights, losses and boxes.

Refactors of :mod:`labelfactory.models` must leave every result bit-identical (README's measured
numbers depend on it). The pins are sha256 prefixes of the state dicts after three AdamW steps, of
the loss history and of the decoded outputs (teacher: global detections, refined local boxes with
and without a transfer calibration, heatmap proposals, out-of-fold rows; student: detections and
heatmap proposals), recorded on the code before the model/decoding split of issue #12. They hold
for one thread on x86-64 CPUs with the pinned torch; a deliberate change of results updates them
(and says so).
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from labelfactory.models import (
    HPDConfig, InputSpec, StudentConfig, TeacherConfig, TrainConfig, build_model, collate, make_local_queries, make_sample,
    train,
)
from labelfactory.models.hpd import HeatmapProposals
from labelfactory.models.student_decode import detect, heatmap_proposals
from labelfactory.models.teacher_decode import out_of_fold, predict
from labelfactory.models.transfer import TransferCalibration
from tests.models.toy import toy_scene

PINNED = {
    "teacher.weights": "61eaa5ea2ec99323",
    "teacher.history": "96671139f293c58c",
    "teacher.outputs": "062403b4749afe49",
    "teacher.calibrated": "ada2af1f76abf956",
    "teacher.out_of_fold": "62e89ae0b91d6785",
    "student.weights": "8c2c3ffb0b4dcde5",
    "student.history": "b935edfe48af8b3f",
    "student.outputs": "5ec7b477fe517b00",
}


def _digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a.detach().numpy() if isinstance(a, torch.Tensor) else np.asarray(a))
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _weights(model) -> str:
    state = model.state_dict()
    return _digest(*(state[k] for k in sorted(state)))


def _history(result) -> str:
    return hashlib.sha256(json.dumps(result.history, sort_keys=True).encode()).hexdigest()[:16]


def _teacher_sample(seed: int, cfg: TeacherConfig):
    frame, boxes, names, images, points = toy_scene(seed, frame_id=f"f{seed}", n=5,
                                                    classes=("car", "pedestrian", "truck", "barrier", "bus"))
    rng = np.random.default_rng(seed + 100)
    gbs = boxes + rng.normal(0, 0.3, boxes.shape) * [1, 1, 0.3, 0.2, 0.2, 0.1, 1]
    gbs[:, 3:6] = np.abs(gbs[:, 3:6]) + 0.1
    target_names = [None if n in cfg.unseen_classes else n for n in names]
    targets = np.where(np.array([t is None for t in target_names])[:, None], np.nan, boxes)
    local = make_local_queries(gbs, names, targets, target_names)
    return make_sample(frame, InputSpec.for_teacher(cfg), boxes, names, local=local, images=images, points=points)


def _teacher_outputs(model, batch) -> str:
    arrays = []
    for p in predict(model, batch, score_threshold=0.0):
        d, r, q = p.detections, p.refined, p.proposals
        arrays += [d.boxes, d.scores, d.labels, d.class_probs, r.boxes, r.scores, r.labels, r.class_probs, r.in_range,
                   q.centers, q.probs, q.labels, q.scores]
    return _digest(*arrays)


@pytest.fixture(scope="module")
def digests():
    torch.set_num_threads(1)
    out = {}
    cfg = TeacherConfig.tiny(lidar=True, unseen_classes=("truck", "bus"))
    teacher = build_model(cfg, 0)
    batch = collate([_teacher_sample(0, cfg), _teacher_sample(1, cfg)])
    out["teacher.history"] = _history(train(teacher, [batch], TrainConfig(steps=3, lr=5e-3, warmup_steps=1)))
    out["teacher.weights"] = _weights(teacher)
    out["teacher.outputs"] = _teacher_outputs(teacher, batch)
    oof = out_of_fold(teacher, batch)
    out["teacher.out_of_fold"] = _digest(oof.labels, oof.boxes, oof.targets, oof.correction, oof.flip_prob)
    teacher.set_transfer(TransferCalibration(0.5, 0.7, 0.3, 0.6, 0.05, 0.25, 0.05))
    out["teacher.calibrated"] = _teacher_outputs(teacher, batch)

    scfg = StudentConfig.tiny(with_velocity=True, unseen_classes=("truck",), hpd=HPDConfig(enabled=True, k=16, warmup_steps=1))
    student = build_model(scfg, 0)
    proposals = HeatmapProposals(torch.tensor([[1.0, 2.0], [-3.0, 4.0]]), torch.full((2, scfg.num_classes), 0.3),
                                 torch.tensor([0, 1]), torch.tensor([0.6, 0.4]))
    samples = []
    for seed in (0, 1):
        frame, boxes, names, _, points = toy_scene(seed, frame_id=f"f{seed}", n=4)
        velocity = np.tile([[1.0, -0.5]], (len(boxes), 1))
        velocity[0] = np.nan
        samples.append(make_sample(frame, InputSpec.for_student(scfg), boxes, names, velocity=velocity, points=points,
                                   teacher_proposals=proposals))
    sbatch = collate(samples)
    out["student.history"] = _history(train(student, [sbatch], TrainConfig(steps=3, lr=5e-3, warmup_steps=1)))
    out["student.weights"] = _weights(student)
    arrays = []
    for d, p in zip(detect(student, sbatch, score_threshold=0.0), heatmap_proposals(student, sbatch)):
        arrays += [d.boxes, d.scores, d.labels, d.class_probs, d.velocity, p.centers, p.probs, p.labels, p.scores]
    out["student.outputs"] = _digest(*arrays)
    return out


@pytest.mark.parametrize("key", sorted(PINNED))
def test_pinned(digests, key):
    assert digests[key] == PINNED[key], f"{key}: {digests[key]} (pinned {PINNED[key]})"
