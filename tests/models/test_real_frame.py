"""Model inputs from the real nuScenes demo keyframe (tests/fixtures/real, see its NOTICE.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.models import InputSpec, StudentConfig, TeacherConfig, build_model, collate, detect, make_sample
from labelfactory.models.grid import BEVGrid
from labelfactory.models.view_transform import project_to_cameras
from tests.data.data_fixture_paths import NUSCENES_DEMO


@pytest.fixture(scope="module")
def frame():
    adapter = make_adapter(DatasetConfig(kind="nuscenes-info", root=str(NUSCENES_DEMO)))
    return adapter.load(adapter.list_frames()[0])


def test_resized_calibration_still_sees_every_gt_box(frame):
    cfg = TeacherConfig.tiny(grid=BEVGrid())
    s = make_sample(frame, InputSpec.for_teacher(cfg), frame.gt.boxes, list(frame.gt.classes))
    assert s.images.shape == (6, 3, 32, 64)
    # Every GT centre projects into at least one camera (a fact of this frame) after resizing to 64 x 32.
    centres = torch.from_numpy(frame.gt.boxes[:, :3]).float()
    _, valid = project_to_cameras(centres, torch.from_numpy(s.intrinsics[None]).float(),
                                  torch.from_numpy(s.lidar2cam[None]).float(), (64, 32))
    assert valid[0].any(dim=0).all()


def test_teacher_and_student_run_on_the_real_frame(frame):
    boxes, names = frame.gt.boxes, list(frame.gt.classes)
    teacher_cfg = TeacherConfig.tiny(lidar=True)
    teacher = build_model(teacher_cfg, 0)
    batch = collate([make_sample(frame, InputSpec.for_teacher(teacher_cfg), boxes, names)])
    assert batch.points.shape[1] == 4 and 0 < batch.points.shape[0] <= teacher_cfg.max_points
    assert float(batch.points[:, 3].max()) <= 1.0
    loss, parts = teacher.training_loss(batch)
    assert torch.isfinite(loss) and parts["matched"] >= 0
    student_cfg = StudentConfig.tiny()
    student = build_model(student_cfg, 0)
    sbatch = collate([make_sample(frame, InputSpec.for_student(student_cfg), boxes, names)])
    loss, _ = student.training_loss(sbatch)
    assert torch.isfinite(loss)
    det = detect(student, sbatch, score_threshold=0.0)[0]
    assert det.boxes.shape[1] == 7 and np.isfinite(det.boxes).all() and len(det) <= student_cfg.max_detections
