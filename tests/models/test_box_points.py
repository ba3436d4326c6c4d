"""Points around local query boxes in their normalised frame: brute force, invariances, encoder."""

from __future__ import annotations

import numpy as np
import torch

from labelfactory.models.box_points import (
    POINT_FEATURES, BoxPointEncoder, gather_box_points, point_priority, to_box_frame, window_half_extents,
)
from labelfactory.geometry.boxes import points_to_box_local


def _brute_force(points: np.ndarray, box: np.ndarray, scale: float, margin: float) -> set[tuple]:
    """Normalised (u, v, t) of every point inside the window of ``box``, by a per-point loop."""
    half = box[3:6] / 2
    window = np.maximum(half * scale, half + margin)
    out = set()
    for p in points:
        d = p[:3] - box[:3]
        c, s = np.cos(box[6]), np.sin(box[6])
        local = np.array([d[0] * c + d[1] * s, -d[0] * s + d[1] * c, d[2]])
        if np.all(np.abs(local) <= window):
            out.add(tuple(np.round(local / half, 6)))
    return out


def _scene(seed: int, n: int = 400):
    rng = np.random.default_rng(seed)
    points = np.c_[rng.uniform(-10, 10, (n, 2)), rng.uniform(-2, 2, n), rng.uniform(0, 1, n)]
    boxes = np.c_[rng.uniform(-6, 6, (5, 2)), rng.uniform(-1, 1, 5), rng.uniform(0.3, 6, (5, 3)), rng.uniform(-np.pi, np.pi, 5)]
    return points, boxes


def test_box_frame_is_the_geometry_modules_convention():
    points, boxes = _scene(3)
    np.testing.assert_allclose(to_box_frame(torch.from_numpy(points), torch.from_numpy(boxes)).numpy(),
                               points_to_box_local(points, boxes), atol=1e-12)


def test_gathered_points_match_brute_force():
    for seed in range(5):
        points, boxes = _scene(seed)
        bp = gather_box_points(torch.from_numpy(points), torch.zeros(len(points), dtype=torch.int64),
                               torch.from_numpy(boxes), torch.zeros(5, dtype=torch.int64), k=1000, scale=1.5, margin=0.5)
        assert bp.features.shape == (5, 1000, POINT_FEATURES)  # k slots, padded
        for i, box in enumerate(boxes):
            got = {tuple(np.round(f[:3], 6)) for f in bp.features[i][bp.valid[i]].numpy()}
            assert got == _brute_force(points, box, 1.5, 0.5)
            feats = bp.features[i][bp.valid[i]].numpy()
            outside = np.maximum(np.abs(feats[:, :2]).max(axis=1) - 1, 0)
            np.testing.assert_allclose(feats[:, 4], outside, atol=1e-12)
            assert np.all(np.isin(np.round(feats[:, 3], 9), np.round(points[:, 3], 9)))


def test_frames_do_not_mix_and_subsets_are_reproducible():
    points, boxes = _scene(0)
    pts = torch.from_numpy(np.concatenate([points, points + [100.0, 0, 0, 0]]))
    frame = torch.repeat_interleave(torch.arange(2), 400)
    b = torch.from_numpy(boxes[:2])
    alone = gather_box_points(pts[:400], frame[:400], b, torch.zeros(2, dtype=torch.int64), k=8)
    second = gather_box_points(pts, frame, b, torch.ones(2, dtype=torch.int64), k=8)
    assert not second.valid.any()  # frame 1's points are 100 m away from these boxes
    both = gather_box_points(pts, frame, b, torch.zeros(2, dtype=torch.int64), k=8)
    torch.testing.assert_close(both.features, alone.features)  # same frame, same kept subset
    assert (alone.counts() <= 8).all()
    assert torch.unique(point_priority(1000)).numel() == 1000


def test_normalised_frame_is_invariant_to_pose_and_scale():
    """An object and its evidence moved, turned and scaled together give the same features."""
    points, boxes = _scene(3)
    box = boxes[0]
    a = gather_box_points(torch.from_numpy(points), torch.zeros(400, dtype=torch.int64), torch.from_numpy(box[None]),
                          torch.zeros(1, dtype=torch.int64), k=400, scale=1.5, margin=0.0)
    f, yaw, shift = 2.5, 1.1, np.array([7.0, -3.0, 0.4])
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    moved_pts = np.c_[(points[:, :3] - box[:3]) * f @ R.T + box[:3] + shift, points[:, 3]]
    moved_box = np.r_[box[:3] + shift, box[3:6] * f, box[6] + yaw]
    b = gather_box_points(torch.from_numpy(moved_pts), torch.zeros(400, dtype=torch.int64),
                          torch.from_numpy(moved_box[None]), torch.zeros(1, dtype=torch.int64), k=400, scale=1.5, margin=0.0)
    key = lambda bp: sorted(map(tuple, np.round(bp.features[0][bp.valid[0]].numpy(), 6)))  # noqa: E731
    assert len(key(a)) > 0 and key(a) == key(b)


def test_window_and_encoder():
    boxes = torch.tensor([[0.0, 0, 0, 0.4, 0.4, 1.0, 0], [0.0, 0, 0, 10.0, 3.0, 3.0, 0]])
    torch.testing.assert_close(window_half_extents(boxes, 1.5, 1.0),
                               torch.tensor([[1.2, 1.2, 1.5], [7.5, 2.5, 2.5]]))
    points, bx = _scene(1)
    bp = gather_box_points(torch.from_numpy(points).float(), torch.zeros(400, dtype=torch.int64),
                           torch.from_numpy(bx).float(), torch.zeros(5, dtype=torch.int64), k=16)
    bp.valid[0] = False  # a box without points
    enc = BoxPointEncoder(24)
    out = enc(bp)
    assert out.shape == (5, 24) and torch.isfinite(out).all()
    torch.testing.assert_close(out[0], enc.empty.detach())
    out.sum().backward()
    assert all(p.grad is not None for p in enc.mlp.parameters())
    # Padding rows do not change the encoding.
    bp.features[1][~bp.valid[1]] = 123.0
    torch.testing.assert_close(enc(bp)[1], out[1].detach())
