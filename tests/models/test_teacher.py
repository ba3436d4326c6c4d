"""BEVOpen3D teacher: shapes, overfitting one batch, local refinement, inference API."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labelfactory.classes import CLASS_INDEX
from labelfactory.models import (
    InputSpec, TeacherConfig, TrainConfig, build_model, collate, make_local_queries, make_sample, train,
)
from labelfactory.models.box_coder import apply_correction, encode_correction
from labelfactory.models.teacher_decode import detect, predict, refine
from tests.models.toy import overfit, toy_scene

CFG = TeacherConfig.tiny()
C = CFG.num_classes


def sample(seed, cfg=CFG, local=None, n=4):
    frame, boxes, names, images, points = toy_scene(seed, frame_id=f"f{seed}", n=n)
    queries = None if local is None else local(boxes, names)
    return make_sample(frame, InputSpec.for_teacher(cfg), boxes, names, local=queries, images=images, points=points)


def test_forward_shapes():
    model = build_model(CFG, 0)
    with_local = sample(0, local=lambda b, n: make_local_queries(b[:3] + 0.2, n[:3], b[:3], n[:3]))
    batch = collate([with_local, sample(1)])
    out = model(batch)
    H, W = CFG.grid.shape
    assert out.bev.shape == (2, CFG.bev_channels, H, W)
    assert out.heatmap_logits.shape == (2, C, H, W)
    assert out.global_.logits.shape == (2, CFG.num_queries, C)
    assert out.global_.box_code.shape == (2, CFG.num_queries, 8)
    assert out.local.logits.shape == (3, C) and out.local.correction.shape == (3, 8)
    assert out.local.batch_index.tolist() == [0, 0, 0] and out.local.has_cells.all()
    loss, parts = model.training_loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and {"heatmap", "global_cls", "global_box", "local_cls", "local_box"} <= set(parts)
    assert all(p.grad is not None for p in model.image_encoder.parameters())


def test_lidar_option_and_mlp_decoder():
    cfg = TeacherConfig.tiny(lidar=True, decoder_kind="mlp")
    model = build_model(cfg, 0)
    batch = collate([sample(0, cfg)])
    assert batch.points is not None
    loss, _ = model.training_loss(batch)
    assert torch.isfinite(loss)
    no_points = TeacherConfig.tiny(local_points=0, local_geometry="decoder", transfer_probes=False)
    assert not InputSpec.for_teacher(no_points).load_points
    with pytest.raises(ValueError, match="no points"):
        model(collate([sample(0, no_points)]))
    local = lambda b, n: make_local_queries(b[:2], n[:2], b[:2], n[:2])  # noqa: E731
    with pytest.raises(ValueError, match="local_points is on"):
        build_model(CFG, 0)(collate([sample(0, no_points, local)]))


def test_overfits_one_batch():
    frame_sample = sample(0)
    model, batch, history = overfit(CFG, frame_sample, steps=60, lr=5e-3)
    losses = [h["loss"] for h in history]
    assert np.mean(losses[-3:]) < 0.3 * np.mean(losses[:3])
    assert history[-1]["heatmap"] < 0.5 * history[0]["heatmap"]
    # Every object is found by a global detection of its class near its centre.
    det = predict(model, batch)[0].detections
    for box, label in zip(frame_sample.boxes, frame_sample.labels):
        same = det.labels == label
        assert same.any() and np.hypot(*(det.boxes[same, :2] - box[:2]).T).min() < 1.5


def test_local_refinement_learns_a_constant_offset():
    shift = np.array([0.15, -0.2, 0.1])  # along the heading / length, across / width, up / height
    scale = np.array([0.8, 1.15, 1.0])

    def gbs(gt, names):  # systematically wrong proposals: shifted in their frame, mis-sized, rotated by -0.25 rad
        b = gt.copy()
        c, s = np.cos(gt[:, 6]), np.sin(gt[:, 6])
        along, across = shift[0] * gt[:, 3], shift[1] * gt[:, 4]
        b[:, 0] -= along * c - across * s
        b[:, 1] -= along * s + across * c
        b[:, 2] -= shift[2] * gt[:, 5]
        b[:, 3:6] *= scale
        b[:, 6] -= 0.25
        return make_local_queries(b, names, gt, names)

    cfg = TeacherConfig.tiny(lambda_rect=4.0)
    batches = [collate([sample(2 * i, cfg, gbs), sample(2 * i + 1, cfg, gbs)]) for i in range(2)]
    model = build_model(cfg, 0)
    train(model, batches, TrainConfig(steps=60, lr=5e-3, warmup_steps=5))
    held_out = collate([sample(100, cfg, gbs)])  # unseen positions, same offset
    refined = refine(model, held_out)[0]
    gt, before = held_out.boxes[0], held_out.local[0].boxes
    centre_err = lambda b: np.abs(b[:, :2] - gt[:, :2]).mean()  # noqa: E731
    size_err = lambda b: np.abs(np.log(b[:, 3:6] / gt[:, 3:6])).mean()  # noqa: E731
    yaw_err = lambda b: np.abs(np.angle(np.exp(1j * (b[:, 6] - gt[:, 6])))).mean()  # noqa: E731
    assert centre_err(refined.boxes) < 0.25 * centre_err(before)
    assert size_err(refined.boxes) < 0.25 * size_err(before)
    assert yaw_err(refined.boxes) < 0.25 * yaw_err(before)
    assert refined.in_range.all() and refined.class_probs.shape == (4, C)
    assert np.allclose(refined.scores, refined.class_probs[np.arange(4), refined.labels])


def test_local_stream_learns_reversed_headings_but_never_flips_symmetric_classes():
    def reversed_gbs(gt, names):  # GBS got every heading backwards (the LiDAR front/back coin flip)
        b = gt.copy()
        b[:, 6] = b[:, 6] + np.pi
        return make_local_queries(b, names, gt, names)

    cfg = TeacherConfig.tiny(lambda_rect=4.0)
    batches = [collate([sample(2 * i, cfg, reversed_gbs), sample(2 * i + 1, cfg, reversed_gbs)]) for i in range(2)]
    model = build_model(cfg, 0)
    before = refine(model, batches[0])[0]
    assert np.allclose(np.cos(before.boxes[:, 6] - batches[0].local[0].boxes[:, 6]), 1.0, atol=0.05)  # flip prior: off
    train(model, batches, TrainConfig(steps=40, lr=5e-3, warmup_steps=5))
    held_out = collate([sample(100, cfg, reversed_gbs)])
    refined = refine(model, held_out)[0]
    gt, names = held_out.boxes[0], [n for n in held_out.local[0].labels]
    yaw_err = np.abs(np.angle(np.exp(1j * (refined.boxes[:, 6] - gt[:, 6]))))
    barrier = np.array([n == CLASS_INDEX["barrier"] for n in names])
    assert barrier.any() and (~barrier).any()
    assert np.all(yaw_err[~barrier] < 0.3)  # headed classes: turned back
    assert np.all(yaw_err[barrier] > np.pi - 0.3)  # a barrier's half turn is the same box: never flipped
    # A cone has no heading: its GBS yaw is kept as it is.
    cone = collate([sample(100, cfg, lambda b, n: make_local_queries(b[:1] + [0, 0, 0, 0, 0, 0, 0.7], ["traffic_cone"]))])
    assert np.isclose(refine(model, cone)[0].boxes[0, 6], cone.local[0].boxes[0, 6], atol=1e-12)


def test_predict_api_and_out_of_range_proposals():
    model = build_model(CFG, 0)
    boxes = np.array([[2.0, 3.0, -1.0, 4.5, 1.9, 1.6, 0.1], [40.0, 0.0, -1.0, 4.5, 1.9, 1.6, 0.0]])
    s0 = sample(0, local=lambda b, n: make_local_queries(boxes, ["bus", "car"]))
    batch = collate([s0, sample(1)])
    preds = predict(model, batch, num_proposals=5, score_threshold=0.0)
    assert model.training  # predict() restores the mode it found
    r = preds[0].refined
    assert preds[1].refined is None
    assert r.in_range.tolist() == [True, False]
    np.testing.assert_array_equal(r.boxes[1], boxes[1])
    assert r.scores[1] == 0 and r.class_probs[1].sum() == 0 and r.labels.tolist() == [CLASS_INDEX["bus"], CLASS_INDEX["car"]]
    d = preds[0].detections
    assert len(d) == CFG.num_queries and np.all(np.diff(d.scores) <= 0) and d.boxes.shape == (CFG.num_queries, 7)
    assert np.all((d.scores >= 0) & (d.scores <= 1)) and np.isnan(d.velocity).all()
    p = preds[0].proposals
    assert len(p) == 5 and p.probs.shape == (5, C) and not p.probs.requires_grad
    assert [len(x) for x in detect(model, batch, score_threshold=2.0)] == [0, 0]


def test_correction_round_trip():
    rng = np.random.default_rng(0)
    boxes = np.c_[rng.uniform(-5, 5, (6, 3)), rng.uniform(0.5, 5, (6, 3)), rng.uniform(-np.pi, np.pi, 6)]
    targets = np.c_[boxes[:, :3] + rng.normal(0, 0.5, (6, 3)), boxes[:, 3:6] * rng.uniform(0.7, 1.4, (6, 3)),
                    rng.uniform(-np.pi, np.pi, 6)]
    code, flip = encode_correction(torch.from_numpy(boxes), torch.from_numpy(targets))
    code, flip = code.numpy(), flip.numpy()
    back = apply_correction(boxes, code, flip, max_log_scale=2.0)
    np.testing.assert_allclose(back[:, :6], targets[:, :6], atol=1e-9)
    np.testing.assert_allclose(np.cos(back[:, 6] - targets[:, 6]), 1.0, atol=1e-9)
    dyaw = np.abs(np.angle(np.exp(1j * (targets[:, 6] - boxes[:, 6]))))
    np.testing.assert_array_equal(flip, dyaw > np.pi / 2)
    assert np.all(code[:, 7] >= 0)  # the residual is within a quarter turn


def test_correction_is_in_the_box_frame_and_relative_to_its_size():
    """The same relative error of a small and a large box, turned any way, has the same code."""
    small = np.array([[3.0, -2.0, -1.0, 2.0, 1.0, 1.5, 0.3]])
    large = np.array([[-20.0, 7.0, 0.5, 10.0, 5.0, 7.5, 2.4]])
    codes = []
    for box in (small, large):
        yaw = box[0, 6]
        # 10 % of the length forward, 20 % of the width to the left, 5 % of the height up, reversed heading.
        shift = 0.1 * box[0, 3] * np.array([np.cos(yaw), np.sin(yaw)]) + 0.2 * box[0, 4] * np.array([-np.sin(yaw), np.cos(yaw)])
        target = box.copy()
        target[0, :2] += shift
        target[0, 2] += 0.05 * box[0, 5]
        target[0, 3:6] *= [1.2, 0.9, 1.0]
        target[0, 6] += np.pi + 0.1
        code, flip = encode_correction(torch.from_numpy(box), torch.from_numpy(target))
        assert flip.tolist() == [True]
        codes.append(code.numpy())
    np.testing.assert_allclose(codes[0], codes[1], atol=1e-9)
    np.testing.assert_allclose(codes[0][0, :3], [0.1, 0.2, 0.05], atol=1e-9)
    np.testing.assert_allclose(np.arctan2(codes[0][0, 6], codes[0][0, 7]), 0.1, atol=1e-9)


def test_unmatched_unseen_proposals_get_no_local_loss():
    cfg = TeacherConfig.tiny(unseen_classes=("bus",))
    model = build_model(cfg, 0)
    box = np.array([[2.0, 3.0, -1.0, 10.0, 2.8, 3.2, 0.1]])
    seen_fp = collate([sample(0, cfg, lambda b, n: make_local_queries(box, ["car"], np.full((1, 7), np.nan), [None]))])
    unseen = collate([sample(0, cfg, lambda b, n: make_local_queries(box, ["bus"], np.full((1, 7), np.nan), [None]))])
    assert model.training_loss(seen_fp)[1]["local_cls"] > 0  # a GBS false positive is pushed to background
    assert model.training_loss(unseen)[1]["local_cls"] == 0


def _same_footprint(a, b):
    from labelfactory.geometry.boxes import box_corners

    ca, cb = box_corners(np.atleast_2d(a)), box_corners(np.atleast_2d(b))
    return all(np.abs(ca[i][:, None, :] - cb[i][None, :, :]).sum(-1).min(1).max() < 1e-6 for i in range(len(ca)))


def test_long_side_first_is_the_same_box_and_round_trips():
    from labelfactory.models.box_coder import long_side_first

    boxes = np.array([[1.0, 2.0, 0.5, 0.5, 2.5, 1.0, 0.3], [4.0, -1.0, 0.0, 4.5, 1.9, 1.6, -2.9]])
    swap = np.array([True, False])
    seen = long_side_first(boxes, swap)
    assert seen[0, 3] == 2.5 and seen[0, 4] == 0.5 and np.isclose(seen[0, 6], 0.3 + np.pi / 2)
    np.testing.assert_array_equal(seen[1], boxes[1])
    assert _same_footprint(seen, boxes)
    np.testing.assert_allclose(long_side_first(seen, swap, inverse=True), boxes, atol=1e-12)


def test_a_barrier_is_refined_the_same_whichever_way_it_is_described():
    """Width-first (nuScenes) or length-first, the local stream sees one box and returns one footprint;
    a car (which has a heading) is never re-described, even one wider than long."""
    model = build_model(CFG, 0)
    barrier = np.array([[6.0, 2.0, -0.5, 0.5, 2.5, 1.0, 0.4]])
    turned = np.array([[6.0, 2.0, -0.5, 2.5, 0.5, 1.0, 0.4 + np.pi / 2]])
    refined = []
    for b in (barrier, turned):
        batch = collate([sample(7, local=lambda gt, n: make_local_queries(np.r_[b, np.c_[gt[:1, :3], [[2.0, 4.0, 1.6, 0.0]]]], ["barrier", "car"]))])
        out = model(batch).local
        assert out.swapped.tolist() == [bool(b[0, 4] > b[0, 3]), False]
        refined.append(refine(model, batch)[0].boxes)
    assert _same_footprint(refined[0][0], refined[1][0])
    assert refined[0][0, 4] > refined[0][0, 3]  # handed back in the convention it came in
