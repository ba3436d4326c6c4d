"""labelfactory.label_policy: the seen GT a learning stage may read and the pseudo labels it adds."""

from __future__ import annotations

import numpy as np

from labelfactory.boxes import Boxes
from labelfactory.classes import get_split
from labelfactory.label_policy import all_class_gt_reading_unseen, pseudo_labels, seen_gt
from tests.stages.helpers import frame

NOVEL4 = get_split("novel4")


def boxset(boxes, classes, scores):
    n = len(classes)
    return Boxes(np.asarray(boxes, float).reshape(-1, 7), classes=np.asarray(classes, object), scores=np.asarray(scores, float),
                 ids=np.asarray([f"p{i}" for i in range(n)], object), sources=np.full(n, "gbs", object))


def test_seen_gt_drops_unseen_classes_and_empty_boxes():
    fr = frame([[10, 0, 0, 4, 2, 1.5, 0], [20, 0, 0, 7, 2.5, 3, 0], [30, 0, 0, 4, 2, 1.5, 0]], ["car", "truck", "car"])
    fr.gt.num_points[2] = 0
    gt = seen_gt(fr, NOVEL4, min_points=1)
    assert gt.ids.tolist() == ["g0"] and gt.classes.tolist() == ["car"]
    assert seen_gt(fr, NOVEL4, min_points=0).ids.tolist() == ["g0", "g2"]


def test_the_oracle_gt_keeps_unseen_classes_and_still_drops_empty_boxes():
    fr = frame([[10, 0, 0, 4, 2, 1.5, 0], [20, 0, 0, 7, 2.5, 3, 0], [30, 0, 0, 4, 2, 1.5, 0], [40, 0, 0, 7, 2.5, 3, 0]],
               ["car", "truck", "car", "truck"])
    fr.gt.num_points[2] = 0
    assert "truck" in NOVEL4.unseen
    gt = all_class_gt_reading_unseen(fr, NOVEL4, min_points=1)
    assert gt.ids.tolist() == ["g0", "g1", "g3"] and gt.classes.tolist() == ["car", "truck", "truck"]
    assert all_class_gt_reading_unseen(fr, NOVEL4, min_points=0).ids.tolist() == ["g0", "g1", "g2", "g3"]
    assert seen_gt(fr, NOVEL4, min_points=0).ids.tolist() == ["g0", "g2"]  # the rule itself is unchanged


def test_pseudo_labels_keep_confident_unseen_boxes_off_seen_gt():
    cands = boxset([[10, 0, 0, 7, 2.5, 3, 0], [10.2, 0, 0, 4, 2, 1.5, 0], [30, 0, 0, 7, 2.5, 3, 0], [40, 0, 0, 7, 2.5, 3, 0],
                    [50, 0, 0, 0.4, 0.4, 0.7, 0]], ["truck", "car", "truck", "truck", "traffic_cone"], [0.9, 0.9, 0.9, 0.1, 0.5])
    seen_boxes = np.array([[10, 0, 0, 4.5, 1.9, 1.6, 0]])
    out = pseudo_labels(cands, NOVEL4, 0.2, seen_boxes, max_seen_overlap=0.1)
    # p0 sits on a seen car, p1 is a seen class, p3 scores too low.
    assert out.ids.tolist() == ["p2", "p4"]
    assert pseudo_labels(cands, NOVEL4, 0.2, np.zeros((0, 7))).ids.tolist() == ["p0", "p2", "p4"]
