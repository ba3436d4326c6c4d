"""``student.sweeps``: the LiDAR clouds the student trains on, and predict reads the same."""

from __future__ import annotations

import numpy as np
import pytest

import labelfactory.stages.predict as predict_stage
import labelfactory.stages.student as student_stage
from labelfactory.config import load_config
from labelfactory.data.frame import Frame
from labelfactory.data.sweeps import Sweep
from labelfactory.models import StudentConfig, build_model
from labelfactory.models.checkpoint import save_artifact
from labelfactory.runtime.stage import FitContext, FrameContext
from tests.models.toy import toy_boxes, toy_points

KEY_TIME = 1_000_000


@pytest.fixture
def swept(tmp_path) -> tuple[Frame, Frame]:
    """``(swept, key_only)``: a frame with 2 past sweeps of moved boxes, and its keyframe alone."""
    rng = np.random.default_rng(0)
    boxes, _ = toy_boxes(rng, 3, extent=8.0)
    paths = []
    for k in range(3):
        moved = boxes.copy()
        moved[:, 0] += k
        path = tmp_path / f"sweep{k}.bin"
        toy_points(rng, moved, per_box=50, ground=100).tofile(path)
        paths.append(str(path))
    past = tuple(Sweep(paths[k], KEY_TIME - 50_000 * k, np.eye(4)) for k in (1, 2))
    return (Frame("f", "s", KEY_TIME, paths[0], "nuscenes_bin", (), nsweeps=3, sweeps=past),
            Frame("f", "s", KEY_TIME, paths[0], "nuscenes_bin", ()))


def _config(*overrides):
    return load_config(None, ["holdout.val_fraction=0.0", 'student.labels="seen_gt"', *overrides])


@pytest.mark.parametrize("sweeps,nsweeps", [(None, 3), (1, 1), (2, 2)])
def test_the_student_trains_on_its_sweeps(swept, tmp_path, sweeps, nsweeps):
    cfg = _config(*([f"student.sweeps={sweeps}"] if sweeps else []))
    ctx = FitContext(cfg.student, cfg, tmp_path / "out", tmp_path / "work", {}, lambda name: iter(()), lambda: iter([swept[0]]))
    items = student_stage.training_items(ctx, cfg.student, False)
    assert [it.frame.nsweeps for it in items] == [nsweeps]


def test_predict_reads_the_sweeps_the_student_trained_on(swept, tmp_path):
    model = build_model(StudentConfig.tiny(), 0)
    save_artifact(tmp_path / "student", model, {})
    artifacts = {"student": tmp_path / "student"}

    def rows(cfg, frame):
        cfg.student.model = StudentConfig.tiny()
        cfg.predict.score_threshold = 0.0
        state = predict_stage.setup(cfg.predict, cfg, artifacts)
        out = predict_stage.run_frame(FrameContext(frame.frame_id, frame, cfg.predict, cfg, {}, artifacts, state))
        assert np.isnan(out["vx"].to_numpy(zero_copy_only=False)).all()  # no velocity head: NaN, compared apart
        return out.drop_columns(["vx", "vy"])

    key_only = rows(_config(), swept[1])
    assert rows(_config("student.sweeps=1"), swept[0]).equals(key_only)
    assert not rows(_config(), swept[0]).equals(key_only)  # unset: every sweep of dataset.sweeps

