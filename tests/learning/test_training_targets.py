"""label_policy.training_targets: seen GT and pseudo labels as one target set, velocities kept."""

from __future__ import annotations

import numpy as np

from labelfactory.boxes import Boxes, object_array
from labelfactory.data.frame import GTBoxes
from labelfactory.label_policy import label_velocity, training_targets

BOX = [1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3]


def test_targets_keep_gt_and_pseudo_label_velocities():
    gt = GTBoxes(np.array([BOX]), np.array(["car"]), np.array([10]), np.array(["g0"]), velocity=np.array([[3.0, 0.5]]))
    pseudo = Boxes(np.array([BOX, BOX]), classes=object_array(["barrier", "truck"]),
                   velocity=np.array([[np.nan, np.nan], [-2.0, 1.0]]))
    boxes, classes, velocity = training_targets(gt, pseudo)
    assert boxes.shape == (3, 7) and classes == ["car", "barrier", "truck"]
    np.testing.assert_array_equal(velocity, [[3.0, 0.5], [np.nan, np.nan], [-2.0, 1.0]])


def test_a_source_without_velocity_gives_nan_targets():
    proposals = Boxes(np.array([BOX]), classes=object_array(["barrier"]))  # GBS proposals carry no velocity
    assert np.isnan(label_velocity(proposals)).all() and label_velocity(proposals).shape == (1, 2)
    boxes, classes, velocity = training_targets(GTBoxes.empty(), Boxes.empty(classes=object))
    assert boxes.shape == (0, 7) and classes == [] and velocity.shape == (0, 2)
