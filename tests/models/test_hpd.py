"""Heatmap Proposal Distillation on hand-built heatmaps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labelfactory.models.config import HPDConfig
from labelfactory.models.grid import BEVGrid
from labelfactory.models.hpd import HeatmapProposals, extract_proposals, greedy_match, hpd_loss

GRID = BEVGrid.tiny()  # 0.8 m cells
C = 10


def heatmap(*peaks: tuple[int, int, int, float]) -> torch.Tensor:
    """(1, C, 32, 32) probabilities with ``(class, iy, ix, value)`` set, zero elsewhere."""
    hm = torch.zeros(1, C, *GRID.shape)
    for c, iy, ix, v in peaks:
        hm[0, c, iy, ix] = v
    return hm


def loss_of(teacher_hm, student_hm, radius=2.0, **kw):
    t = extract_proposals(teacher_hm, GRID, k=8)
    s = extract_proposals(student_hm, GRID, k=8)
    return hpd_loss(t, s, radius, **kw)


def test_zero_when_equal():
    hm = heatmap((0, 10, 10, 0.9), (5, 20, 3, 0.6))
    loss, matches = loss_of(hm, hm.clone())
    assert matches == 2 and float(loss) == 0.0


def test_matched_pair_hand_value_and_gradient():
    teacher = heatmap((0, 10, 10, 0.9))
    student = heatmap((0, 10, 11, 0.6), (3, 10, 11, 0.1)).requires_grad_(True)  # one cell (0.8 m) away
    loss, matches = loss_of(teacher, student, lambda_prior=1.0, lambda_score=1.0)
    # p_T = 0.9 e_0, p_S = 0.6 e_0 + 0.1 e_3: prior = 0.3² + 0.1², score = |0.6 - 0.9|; one match, w cancels.
    assert matches == 1
    assert float(loss.detach()) == pytest.approx(0.09 + 0.01 + 0.3)
    loss.backward()
    assert student.grad[0, 0, 10, 11] < 0 and student.grad[0, 3, 10, 11] > 0  # pulled up / pushed down


def test_lambdas_weight_the_two_terms():
    teacher = heatmap((0, 10, 10, 0.9))
    student = heatmap((0, 10, 10, 0.5))
    loss, _ = loss_of(teacher, student, lambda_prior=2.0, lambda_score=0.5)
    assert float(loss) == pytest.approx(2.0 * 0.16 + 0.5 * 0.4)


def test_radius_and_class_mismatch_prevent_matches():
    teacher = heatmap((0, 10, 10, 0.9))
    far = heatmap((0, 10, 13, 0.6))  # 2.4 m away
    assert loss_of(teacher, far, radius=2.0)[1] == 0 and float(loss_of(teacher, far, radius=2.0)[0]) == 0.0
    assert loss_of(teacher, far, radius=2.5)[1] == 1
    other_class = heatmap((1, 10, 10, 0.9))
    assert loss_of(teacher, other_class)[1] == 0


def test_confidence_weighted_average():
    teacher = heatmap((0, 5, 5, 0.8), (2, 20, 20, 0.2))
    student = heatmap((0, 5, 5, 0.6), (2, 20, 20, 0.6))
    loss, matches = loss_of(teacher, student, lambda_prior=1.0, lambda_score=0.0)
    assert matches == 2
    assert float(loss) == pytest.approx((0.8 * 0.2**2 + 0.2 * 0.4**2) / (0.8 + 0.2))


def test_greedy_matching_serves_confident_teacher_first():
    t_centers = np.array([[0.0, 0.0], [1.0, 0.0]])
    s_centers = np.array([[0.9, 0.0], [3.5, 0.0]])
    ti, si = greedy_match(t_centers, np.array([0, 0]), np.array([0.3, 0.9]), s_centers, np.array([0, 0]), radius=1.0)
    # Teacher 1 (0.9) takes the student 0.1 m away; teacher 0's only neighbour (0.9 m) is taken.
    assert ti.tolist() == [1] and si.tolist() == [0]
    ti, si = greedy_match(t_centers, np.array([0, 0]), np.array([0.3, 0.9]), s_centers, np.array([0, 0]), radius=4.0)
    assert ti.tolist() == [1, 0] and si.tolist() == [0, 1]


def test_proposal_round_trip_and_schedule():
    props = extract_proposals(heatmap((4, 3, 7, 0.7)), GRID, k=5)[0]
    assert len(props) == 1 and props.labels.tolist() == [4]
    assert props.centers[0].tolist() == pytest.approx([-12.8 + 7.5 * 0.8, -12.8 + 3.5 * 0.8])
    back = HeatmapProposals.from_numpy(**props.to_numpy())
    assert torch.equal(back.probs, props.probs) and torch.allclose(back.centers, props.centers)
    sched = HPDConfig(enabled=True, warmup_steps=10, interval=5)
    assert [s for s in range(30) if sched.active(s)] == [10, 15, 20, 25]
    assert not HPDConfig(enabled=False, warmup_steps=0).active(3)
