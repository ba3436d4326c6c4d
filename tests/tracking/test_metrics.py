"""The report's track errors: devkit 2 m matching, heading reversal, AVE of moving GT."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa

from labelfactory.schemas.codecs import labels_table
from labelfactory.tracking.metrics import class_errors, pooled

RANGE = {"truck": 50.0, "traffic_cone": 30.0}


def _gt(rows):
    return pa.Table.from_pylist([{"frame_id": f, "class_name": c, "x": x, "y": y, "z": 1.0, "l": 8.0, "w": 2.5, "h": 3.0,
                                  "yaw": yaw, "num_points": n, "vx": vx, "vy": 0.0} for f, c, x, y, yaw, vx, n in rows])


def test_reversal_velocity_and_scale_of_matched_boxes():
    gt = _gt([("f0", "truck", 10, 0, 0.0, 5.0, 30), ("f0", "truck", 20, 5, 0.0, 0.0, 30),
              ("f0", "truck", 30, 5, 0.0, 5.0, 0),  # no points: not scored
              ("f0", "traffic_cone", 8, 2, 0.0, 0.0, 5)])
    boxes = labels_table("f0", np.array([[10.5, 0, 1, 8, 2.5, 3, math.pi], [20, 5.2, 1, 4, 2.5, 3, 0.1],
                                         [30, 5, 1, 8, 2.5, 3, 0.0], [8, 2, 0.3, 0.4, 0.4, 0.8, 1.0]]),
                         ["truck", "truck", "truck", "traffic_cone"], np.array([0.9, 0.8, 0.7, 0.5]), "local",
                         ["a", "b", "c", "d"], [[], [], [], []], velocity=np.array([[4.0, 0], [np.nan, np.nan], [0, 0], [0, 0]]))
    per_class = class_errors(gt, boxes, ["truck", "traffic_cone", "bus"], ["f0"], RANGE)
    truck = per_class["truck"]
    assert truck["matches"] == 2 and truck["moving"] == 1
    assert truck["heading_reversal"] == 0.5 and truck["heading_reversal_moving"] == 1.0
    assert truck["vel_err_moving"] == 1.0 and truck["velocity_known"] == 1.0
    assert math.isclose(truck["scale_err"], 0.25)  # half the length: IoU 1/2, mean of 0 and 1/2
    assert per_class["traffic_cone"]["heading_reversal"] is None, "cones have no heading"
    assert "bus" not in per_class
    total = pooled(per_class)
    assert total["matches"] == 3 and total["heading_reversal"] == 0.5 and total["vel_err_moving"] == 1.0
