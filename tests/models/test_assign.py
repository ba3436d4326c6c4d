"""Class-aware Hungarian assignment on hand-built cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labelfactory.models.assign import FORBIDDEN, MatchWeights, hungarian_assign, matching_cost, size_iou

EXTENT = (25.6, 25.6)
CAR = [4.5, 1.9, 1.6]


def boxes(*rows):
    return np.array([[x, y, 0.0, *size, 0.0] for x, y, size in rows])


def test_size_iou():
    assert size_iou(np.array([[2, 2, 2]]), np.array([[2, 2, 2], [1, 2, 2], [4, 4, 4]])).tolist()[0] == [1.0, 0.5, 0.125]


def test_cross_class_pairs_are_forbidden_and_unmatched():
    logits = torch.zeros(2, 10)
    pred = boxes((0, 0, CAR), (10, 0, CAR))
    gt = boxes((0.2, 0, CAR), (10, 0, CAR))
    cost = matching_cost(logits, pred, np.array([0, 0]), gt, np.array([0, 5]), EXTENT)
    assert cost[0, 1] == FORBIDDEN and cost[1, 1] == FORBIDDEN and cost[0, 0] < FORBIDDEN
    qi, gj = hungarian_assign(cost)
    assert qi.tolist() == [0] and gj.tolist() == [0]  # the pedestrian target has no pedestrian query


def test_assignment_prefers_near_and_confident_queries():
    pred = boxes((0, 0, CAR), (5, 0, CAR), (5.3, 0, CAR))
    gt = boxes((5.2, 0, CAR), (0.1, 0, CAR))
    logits = torch.full((3, 10), -4.0)
    logits[2, 0] = 4.0  # query 2 is confident
    qi, gj = hungarian_assign(matching_cost(logits, pred, np.zeros(3, int), gt, np.zeros(2, int), EXTENT))
    assert dict(zip(gj.tolist(), qi.tolist())) == {0: 2, 1: 0}


def test_cost_terms_hand_values():
    logits = torch.zeros(1, 10)  # p = 0.5: focal cost = 0.25*0.25*log2 - 0.75*0.25*log2
    pred = boxes((1.0, 2.0, [2, 2, 2]))
    gt = boxes((3.56, 0.72, [1, 2, 2]))
    cost = matching_cost(logits, pred, np.array([3]), gt, np.array([3]), EXTENT)
    focal = (0.25 * 0.25 - 0.75 * 0.25) * np.log(2.0)
    expected = 0.15 * focal + 0.25 * (2.56 + 1.28) / 25.6 + 0.25 * (1 - 0.5)
    assert cost[0, 0] == pytest.approx(expected, abs=1e-9)


def test_min_size_iou_and_distance_gates():
    logits = torch.zeros(2, 10)
    pred = boxes((0, 0, CAR), (20, 0, [0.6, 0.6, 1.7]))
    gt = boxes((0, 0, [0.7, 0.7, 1.75]), (20, 0, [0.7, 0.7, 1.75]))
    labels = np.zeros(2, int)
    free = hungarian_assign(matching_cost(logits, pred, labels, gt, labels, EXTENT))
    assert sorted(free[1].tolist()) == [0, 1]
    gated = MatchWeights(min_size_iou=0.3)  # the car-sized query cannot take a pedestrian-sized target
    qi, gj = hungarian_assign(matching_cost(logits, pred, labels, gt, labels, EXTENT, gated))
    assert qi.tolist() == [1] and gj.tolist() == [1]
    far = MatchWeights(max_center_distance=1.0)
    pred_far = boxes((0, 0, CAR), (25, 0, CAR))
    gt_far = boxes((0.5, 0, CAR), (20, 0, CAR))
    qi, gj = hungarian_assign(matching_cost(logits, pred_far, labels, gt_far, labels, EXTENT, far))
    assert qi.tolist() == [0] and gj.tolist() == [0]


def test_empty_inputs():
    pred = boxes(*[(0, 0, CAR)] * 3)
    cost = matching_cost(torch.zeros(3, 10), pred, np.zeros(3, int), np.zeros((0, 7)), np.zeros(0, int), EXTENT)
    assert cost.shape == (3, 0)
    qi, gj = hungarian_assign(cost)
    assert qi.size == 0 and gj.size == 0
