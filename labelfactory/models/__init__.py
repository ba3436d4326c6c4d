"""labelfactory.models: the BEVOpen3D teacher, the CenterPoint-style student, their losses and HPD.

Typical use (stage code)::

    from labelfactory.models import (InputSpec, TeacherConfig, TrainConfig, build_model, collate,
                                     load_model, make_local_queries, make_sample, save_model, train)

    cfg = TeacherConfig(unseen_classes=split.unseen)
    spec = InputSpec.for_teacher(cfg)
    batches = [collate([make_sample(frame, spec, boxes, class_names, local=make_local_queries(...))
                        for frame, boxes, class_names in group]) for group in groups]
    teacher = build_model(cfg, seed=0)
    train(teacher, batches, TrainConfig(steps=500), work_dir=ctx.work_dir, progress=True)
    save_model(teacher, ctx.out_dir / "teacher.pt")
    predictions = predict(load_model(path), batch)   # per frame: refined, detections, proposals
    detections = detect(student, batch)              # the student's boxes
"""

from labelfactory.models.batch import Batch, FrameSample, InputSpec, LocalQueries, collate, make_local_queries, make_sample
from labelfactory.models.checkpoint import build_model, load_model, save_model
from labelfactory.models.config import HPDConfig, StudentConfig, TeacherConfig, TrainConfig
from labelfactory.models.detections import Detections, RefinedBoxes
from labelfactory.models.grid import BEVGrid
from labelfactory.models.hpd import HeatmapProposals, hpd_loss
from labelfactory.models.student import CenterPointStudent
from labelfactory.models.student_decode import detect
from labelfactory.models.teacher import BEVTeacher
from labelfactory.models.teacher_decode import TeacherPrediction, out_of_fold, predict
from labelfactory.models.train import TrainResult, train

__all__ = [
    "BEVGrid", "BEVTeacher", "Batch", "CenterPointStudent", "Detections", "FrameSample", "HPDConfig", "HeatmapProposals",
    "InputSpec", "LocalQueries", "RefinedBoxes", "StudentConfig", "TeacherConfig", "TeacherPrediction", "TrainConfig",
    "TrainResult", "build_model", "collate", "detect", "hpd_loss", "load_model", "make_local_queries", "make_sample",
    "out_of_fold", "predict", "save_model", "train",
]
