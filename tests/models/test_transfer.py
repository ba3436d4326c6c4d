"""Leave-one-seen-class-out transfer calibration: the choice rule, probe isolation, refine's use of it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labelfactory.classes import CLASS_INDEX
from labelfactory.models import TeacherConfig, TrainConfig, build_model, collate, make_local_queries, train
from labelfactory.models.box_coder import apply_correction, encode_correction
from labelfactory.models.teacher_decode import out_of_fold, refine
from labelfactory.models.cover import ReturnExtremes
from labelfactory.models.transfer import COVER_REACHES, OutOfFold, TransferCalibration, calibrate, ensemble, scale_correction
from tests.models.test_teacher import sample


def _oof(classes, n, gbs_error, predicted, flip_right=None, seed=0):
    """Out-of-fold rows: GT boxes, GBS boxes = GT with ``gbs_error`` (centre m along x, log length,
    yaw rad), and probe corrections ``predicted(code)``. ``flip_right=None``: headings right, every
    flip probability 0.9; otherwise every GBS heading reversed, flip probability 0.9 if
    ``flip_right`` else 0.1."""
    rng = np.random.default_rng(seed)
    labels, boxes, targets, corr, flips = [], [], [], [], []
    for c in classes:
        gt = np.c_[rng.uniform(-20, 20, (n, 2)), np.zeros(n), np.full((n, 3), [4.0, 2.0, 1.5]), rng.uniform(-3, 3, n)]
        b = gt.copy()
        b[:, 0] += gbs_error[0]
        b[:, 3] *= np.exp(gbs_error[1])
        b[:, 6] += gbs_error[2] + (np.pi if flip_right is not None else 0.0)
        code, _ = encode_correction(torch.from_numpy(b), torch.from_numpy(gt))
        labels.append(np.full(n, CLASS_INDEX[c]))
        boxes.append(b)
        targets.append(gt)
        corr.append(predicted(code.numpy()))
        flips.append(np.full(n, 0.9 if flip_right else 0.1) if flip_right is not None else np.full(n, 0.9))
    m = sum(len(b) for b in boxes)
    return OutOfFold(np.concatenate(labels), np.concatenate(boxes), np.concatenate(targets), np.concatenate(corr),
                     np.concatenate(flips), ReturnExtremes.no_returns(m, COVER_REACHES))


def test_ensemble_averages_corrections_and_flip_probabilities():
    a = np.array([[0.1, 0.0, 0.0, 0.2, 0.0, 0.0, np.sin(0.2), np.cos(0.2)]])
    b = np.array([[0.3, 0.0, 0.0, 0.0, 0.0, 0.0, np.sin(-0.2), np.cos(-0.2)]])
    k, p = ensemble(np.stack([a, b]), np.array([[0.9], [0.2]]))
    np.testing.assert_allclose(k[0, :6], [0.2, 0, 0, 0.1, 0, 0])
    np.testing.assert_allclose(k[0, 6:], [0.0, 1.0], atol=1e-12)  # opposite turns cancel: a unit vector
    np.testing.assert_allclose(p, [0.55])


def test_scale_correction_shrinks_each_component():
    code = np.array([[0.1, -0.2, 0.05, 0.3, -0.1, 0.2, np.sin(0.4), np.cos(0.4)]])
    np.testing.assert_allclose(scale_correction(code, 1, 1, 1), code)
    half = scale_correction(code, 0.5, 0.0, 0.25)
    np.testing.assert_allclose(half[0, :3], code[0, :3] / 2)
    np.testing.assert_allclose(half[0, 3:6], 0.0)
    np.testing.assert_allclose(half[0, 6:], [np.sin(0.1), np.cos(0.1)])
    box = np.array([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3]])
    np.testing.assert_allclose(apply_correction(box, scale_correction(code, 0, 0, 0), [False], 2.0), box)


def test_calibration_keeps_what_transfers_and_drops_what_does_not():
    classes = ["car", "pedestrian", "barrier"]

    # Probes that predict the exact correction of classes they never saw: everything transfers.
    exact = calibrate(_oof(classes, 20, (0.5, 0.3, 0.2), lambda k: k), 2.0)
    assert (exact.center, exact.size, exact.yaw) == (1.0, 1.0, 1.0)

    # Probes that push the other way (a class-specific bias): nothing of it is applied.
    wrong = calibrate(_oof(classes, 20, (0.5, 0.3, 0.2), lambda k: np.c_[-k[:, :6], k[:, 6:7] * -1, k[:, 7:]]), 2.0)
    assert (wrong.center, wrong.size, wrong.yaw) == (0.0, 0.0, 0.0)
    pc = wrong.per_class["car"]
    assert pc["center"]["full"] > pc["center"]["gbs"] and pc["center"]["calibrated"] == pytest.approx(pc["center"]["gbs"])

    # Probes that overshoot by 2x: half of it is best.
    over = calibrate(_oof(classes, 20, (0.5, 0.3, 0.0), lambda k: np.c_[2 * k[:, :6], k[:, 6:]]), 2.0)
    assert over.center == pytest.approx(0.5) and over.size == pytest.approx(0.5)


def test_a_correction_that_hurts_one_held_out_class_is_not_applied():
    """Great for two classes, harmful for a third: a new class may be like the third."""
    helps = _oof(["car", "pedestrian"], 20, (0.5, 0.3, 0.0), lambda k: k)
    hurts = _oof(["barrier"], 20, (0.5, 0.3, 0.0), lambda k: np.c_[-k[:, :6], k[:, 6:]], seed=1)
    both = OutOfFold.concat([helps, hurts])
    cal = calibrate(both, 2.0)
    assert (cal.center, cal.size) == (0.0, 0.0)
    lenient = calibrate(both, 2.0, max_harm=10.0)  # the plain class-balanced optimum would take it
    assert lenient.center > 0 and lenient.size > 0


def test_calibration_flips_only_when_flips_are_right_on_held_out_classes():
    classes = ["car", "trailer"]
    identity = lambda k: np.c_[np.zeros((k.shape[0], 6)), np.zeros(k.shape[0]), np.ones(k.shape[0])]  # noqa: E731
    right = calibrate(_oof(classes, 15, (0, 0, 0), identity, flip_right=True), 2.0)
    assert right.flip_threshold < 1.0
    wrong = calibrate(_oof(classes, 15, (0, 0, 0), identity, flip_right=None), 2.0)  # confident flips of right headings
    assert wrong.flip_threshold == 1.0


def test_nothing_is_validated_without_enough_held_out_pairs():
    cal = calibrate(_oof(["car"], 3, (0.5, 0.3, 0.2), lambda k: k), 2.0)
    assert (cal.center, cal.size, cal.yaw, cal.flip_threshold) == (0.0, 0.0, 0.0, 1.0) and cal.per_class == {}


def _gbs_shifted(gt, names):
    b = gt.copy()
    b[:, 0] += 0.4
    return make_local_queries(b, names, gt, names)


def test_probes_never_learn_their_own_class_and_never_shape_the_teacher():
    cfg = TeacherConfig.tiny(unseen_classes=("truck", "bus"))
    model = build_model(cfg, 0)
    probes = model.transfer_probes
    assert probes is not None and CLASS_INDEX["truck"] not in probes.held_out
    cars = lambda gt, names: _gbs_shifted(gt, ["car"] * len(names))  # noqa: E731  every matched row is a car
    batch = collate([sample(0, cfg, cars)])
    out = model(batch).local
    _, _, _, p_box, p_flip = model._local_loss(out, batch)
    (p_box + p_flip).backward()
    car = probes.held_out.index(CLASS_INDEX["car"])
    for j in range(len(probes.held_out)):
        grads = [p.grad for m in (probes.encoders[j], probes.geometry_heads[j], probes.yaw_heads[j]) for p in m.parameters()]
        touched = any(g is not None and g.abs().sum() > 0 for g in grads)
        assert touched == (j != car)  # the car probe is trained on every class but cars
    # The probes read only the raw box points: their loss reaches no teacher parameter.
    probe_params = {id(p) for p in probes.parameters()}
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.parameters() if id(p) not in probe_params)


def test_refine_gives_unseen_classes_only_the_calibrated_part():
    cfg = TeacherConfig.tiny(lambda_rect=4.0, unseen_classes=("truck",))
    batches = [collate([sample(2 * i, cfg, _gbs_shifted), sample(2 * i + 1, cfg, _gbs_shifted)]) for i in range(2)]
    model = build_model(cfg, 0)
    train(model, batches, TrainConfig(steps=30, lr=5e-3, warmup_steps=5))
    oof = out_of_fold(model, batches[0])
    assert len(oof.labels) > 0 and not np.isin(oof.labels, [CLASS_INDEX["truck"]]).any()
    held = collate([sample(100, cfg, lambda gt, n: make_local_queries(gt[:2] + [0.4, 0, 0, 0, 0, 0, 0.0], ["truck", "car"]))])
    full = refine(model, held)[0].boxes
    model.set_transfer(TransferCalibration(0.0, 0.0, 0.0, 1.0))
    assert model.transfer_calibration == TransferCalibration(0.0, 0.0, 0.0, 1.0)
    gated = refine(model, held)[0].boxes
    np.testing.assert_allclose(gated[0], held.local[0].boxes[0], atol=1e-12)  # unseen truck: left as GBS made it
    np.testing.assert_allclose(gated[1], full[1], atol=1e-12)  # seen car: the full correction
    assert not np.allclose(full[0], gated[0])
    # Uncalibrated, an unseen box gets the probes' ensemble correction, not the local stream's own.
    model.eval()
    with torch.no_grad():
        out = model(held).local
    k, p = ensemble(out.probe_correction.double().numpy(), torch.sigmoid(out.probe_flip_logit).double().numpy())
    expected = apply_correction(held.local[0].boxes[:1], k[:1], p[:1] > 0.5, cfg.max_log_scale)
    np.testing.assert_allclose(full[0], expected[0], atol=1e-6)
    own = apply_correction(held.local[0].boxes[:1], out.correction[:1].double().numpy(),
                           torch.sigmoid(out.flip_logit[:1]).numpy() > 0.5, cfg.max_log_scale)
    assert not np.allclose(full[0], own[0], atol=1e-6)
    # The calibration is part of the saved weights.
    state = model.state_dict()
    assert torch.equal(state["transfer"], TransferCalibration(0.0, 0.0, 0.0, 1.0).as_tensor())


def test_the_teacher_trains_the_same_with_and_without_probes():
    """Detached inputs and their own gradient-clipping group: the probes change no teacher weight,
    even when clipping binds (a tiny clip norm)."""
    weights = []
    for probes in (True, False):
        cfg = TeacherConfig.tiny(unseen_classes=("truck",), transfer_probes=probes)
        batches = [collate([sample(0, cfg, _gbs_shifted), sample(1, cfg, _gbs_shifted)])]
        model = build_model(cfg, 0)
        train(model, batches, TrainConfig(steps=3, lr=5e-3, warmup_steps=1, grad_clip=0.01))
        weights.append({k: v for k, v in model.state_dict().items() if not k.startswith("transfer")})
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_out_of_fold_rows_come_from_the_probe_that_held_their_class_out():
    cfg = TeacherConfig.tiny(unseen_classes=("truck",))
    model = build_model(cfg, 0)
    batch = collate([sample(3, cfg, _gbs_shifted, n=6)])
    oof = out_of_fold(model, batch)
    model.eval()
    with torch.no_grad():
        out = model(batch).local
    q = batch.local[0]
    rows = np.flatnonzero(q.matched & ~np.isin(q.target_labels, [CLASS_INDEX["truck"]]))
    assert len(oof.labels) == rows.size > 1 and len(set(oof.labels.tolist())) > 1
    for k, r in enumerate(rows):
        j = model.transfer_probes.held_out.index(int(q.target_labels[r]))
        np.testing.assert_allclose(oof.correction[k], out.probe_correction[j, r].double().numpy())
        assert not np.allclose(oof.correction[k], out.probe_correction[(j + 1) % len(model.transfer_probes.held_out), r])


def test_without_probes_unseen_classes_get_the_local_streams_own_correction():
    cfg = TeacherConfig.tiny(unseen_classes=("truck",), transfer_probes=False, flip_threshold=0.0)
    model = build_model(cfg, 0)
    held = collate([sample(100, cfg, lambda gt, n: make_local_queries(gt[:1], ["truck"]))])
    model.eval()
    with torch.no_grad():
        out = model(held).local
    own = apply_correction(held.local[0].boxes, out.correction.double().numpy(), np.ones(1, bool), cfg.max_log_scale)
    np.testing.assert_allclose(refine(model, held)[0].boxes, own, atol=1e-6)  # flip_threshold 0: always flipped
