"""labelfactory.learning: targets, seeded frame batches, schedules, history logs, output rows."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from labelfactory.classes import get_split
from labelfactory.learning import (
    BoxSet, FrameBatches, HistoryLog, history_summary, labels_table, pseudo_labels, seen_gt, training_schedule,
)
from labelfactory.models import FrameSample, TrainConfig
from labelfactory.schemas import LABELS
from tests.stages.helpers import frame

NOVEL4 = get_split("novel4")


def boxset(boxes, classes, scores):
    n = len(classes)
    return BoxSet(np.asarray(boxes, float).reshape(-1, 7), np.asarray(classes, object), np.asarray(scores, float),
                  np.asarray([f"p{i}" for i in range(n)], object), np.full(n, "gbs", object))


def test_seen_gt_drops_unseen_classes_and_empty_boxes():
    fr = frame([[10, 0, 0, 4, 2, 1.5, 0], [20, 0, 0, 7, 2.5, 3, 0], [30, 0, 0, 4, 2, 1.5, 0]], ["car", "truck", "car"])
    fr.gt.num_points[2] = 0
    gt = seen_gt(fr, NOVEL4, min_points=1)
    assert gt.ids.tolist() == ["g0"] and gt.classes.tolist() == ["car"]
    assert seen_gt(fr, NOVEL4, min_points=0).ids.tolist() == ["g0", "g2"]


def test_pseudo_labels_keep_confident_unseen_boxes_off_seen_gt():
    cands = boxset([[10, 0, 0, 7, 2.5, 3, 0], [10.2, 0, 0, 4, 2, 1.5, 0], [30, 0, 0, 7, 2.5, 3, 0], [40, 0, 0, 7, 2.5, 3, 0],
                    [50, 0, 0, 0.4, 0.4, 0.7, 0]], ["truck", "car", "truck", "truck", "traffic_cone"], [0.9, 0.9, 0.9, 0.1, 0.5])
    seen_boxes = np.array([[10, 0, 0, 4.5, 1.9, 1.6, 0]])
    out = pseudo_labels(cands, NOVEL4, 0.2, seen_boxes, max_seen_overlap=0.1)
    # p0 sits on a seen car, p1 is a seen class, p3 scores too low.
    assert out.ids.tolist() == ["p2", "p4"]
    assert pseudo_labels(cands, NOVEL4, 0.2, np.zeros((0, 7))).ids.tolist() == ["p0", "p2", "p4"]


def test_frame_batches_depend_on_the_step_alone_and_cover_each_epoch():
    built = []

    def build(item):
        built.append(item)
        return FrameSample(str(item))

    batches = FrameBatches(list(range(7)), build, frames_per_batch=2, seed=3)
    assert batches.batches_per_epoch == 3
    epoch0 = [i for s in range(3) for i in batches.indices(s)]
    assert len(set(epoch0)) == 6  # one permutation per epoch, the remainder left out
    assert [batches.indices(s) for s in range(9)] == [FrameBatches(list(range(7)), build, 2, 3).indices(s) for s in range(9)]
    assert batches.indices(3) != batches.indices(0) or batches.indices(4) != batches.indices(1)
    assert batches(5).frame_ids == [str(i) for i in batches.indices(5)]
    assert FrameBatches([1], build, 4, 0).batches_per_epoch == 1
    with pytest.raises(ValueError):
        FrameBatches([], build, 2, 0)


def test_training_schedule_counts_epochs_and_caps_steps():
    train = TrainConfig(steps=800, warmup_steps=50)
    assert training_schedule(train, 5.0, 120).steps == 600
    assert training_schedule(train, 10.0, 120).steps == 800
    short = training_schedule(train, 2.0, 6)
    assert short.steps == 12 and short.warmup_steps == 2
    assert training_schedule(train, 0.0, 6).steps == 800


def test_history_log_keeps_the_last_record_of_each_step(tmp_path):
    log = HistoryLog(tmp_path)
    for step in range(4):
        log(step, {"loss": 10.0 - step})
    for step in (2, 3):  # a resumed run logs the steps after its checkpoint again
        log(step, {"loss": 1.0 * step})
    with open(log.path, "a") as fh:
        fh.write('{"step": 4, "lo')  # cut short by a crash
    history = log.read()
    assert [h["step"] for h in history] == [0, 1, 2, 3] and [h["loss"] for h in history] == [10.0, 9.0, 2.0, 3.0]
    summary = history_summary(history, every=2)
    assert summary["steps"] == 4 and [b["loss"] for b in summary["blocks"]] == [9.5, 2.5]


def test_labels_table_follows_the_schema():
    tbl = labels_table("f0", np.array([[1, 2, 0, 4, 2, 1.5, 0.1]]), ["truck"], np.array([1.2]), "local", ["local:p0"], [["p0"]])
    assert tbl.schema.equals(LABELS)
    row = tbl.to_pylist()[0]
    assert row["score"] == 1.0 and row["parents"] == ["p0"] and row["source"] == "local" and np.isnan(row["vx"])
    empty = labels_table("f0", np.zeros((0, 7)), [], np.zeros(0), "global", [], [])
    assert empty.num_rows == 0 and empty.schema.equals(LABELS)
    assert BoxSet.from_table(pa.concat_tables([tbl, empty])).ids.tolist() == ["local:p0"]
