"""A teacher that cannot help says why (``model.json`` ``limits``, one log line each at run)."""

from __future__ import annotations

from labelfactory.models.transfer import TransferCalibration
from labelfactory.stages.teacher import FEW_FRAMES, FEW_STEPS, teacher_limits

ZERO = TransferCalibration(0.0, 0.0, 0.0, 1.0, per_class={})
USED = TransferCalibration(0.5, 0.0, 0.0, 1.0, per_class={})


def test_one_seen_class_means_no_leave_one_class_out():
    (line,) = teacher_limits(("car",), ZERO, 800, 100)
    assert "one seen class (car)" in line and "leave-one-class-out" in line


def test_an_all_zero_calibration_is_named():
    (line,) = teacher_limits(("car", "pedestrian"), ZERO, 800, 100)
    assert "all zero" in line and "GBS boxes" in line
    assert teacher_limits(("car", "pedestrian"), USED, 800, 100) == []
    assert teacher_limits(("car", "pedestrian"), None, 800, 100) == []  # no probes: the local stream's own correction


def test_too_few_steps_or_frames():
    assert "trained 10 steps on 100 frames" in teacher_limits(("car", "bus"), USED, 10, 100)[0]
    assert teacher_limits(("car", "bus"), USED, FEW_STEPS, FEW_FRAMES - 1)
    assert teacher_limits(("car", "bus"), USED, FEW_STEPS, FEW_FRAMES) == []
