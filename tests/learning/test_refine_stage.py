"""refine and teacher_heatmaps: unseen classes only, ids that line up, score and class options."""

from __future__ import annotations

import numpy as np
import pyarrow.compute as pc

from labelfactory.classes import CLASS_INDEX, CLASSES
from labelfactory.boxes import Boxes
from labelfactory.models import RefinedBoxes
from labelfactory.models.detections import Detections
from labelfactory.schemas import HEATMAP_PROPOSALS, LABELS
from labelfactory.stages.refine import RefineConfig, global_rows, local_rows
from labelfactory.store.shards import read_stage
from labelfactory.models import HeatmapProposals

UNSEEN = np.array([CLASS_INDEX[c] for c in ("truck", "bus", "motorcycle", "traffic_cone")])


def test_refine_writes_only_unseen_classes_with_gbs_parents(chain_run):
    cfg, run_dir = chain_run
    split = cfg.classes.split_obj()
    refine, gbs = read_stage(run_dir / "refine"), read_stage(run_dir / "gbs")
    assert refine.schema.equals(LABELS, check_metadata=False)
    assert set(refine["class_name"].to_pylist()) <= set(split.unseen)
    assert set(refine["source"].to_pylist()) <= {"local", "global"}
    scores = refine["score"].to_numpy()
    assert np.all((scores >= 0) & (scores <= 1))
    assert len(set(refine["label_id"].to_pylist())) == refine.num_rows
    local = refine.filter(pc.equal(refine["source"], "local")).to_pylist()
    unseen_gbs = {r["proposal_id"]: r for r in gbs.to_pylist() if r["class_name"] in split.unseen}
    assert local, "the tiny run has unseen GBS proposals"
    for row in local:
        (parent,) = row["parents"]
        assert parent in unseen_gbs and unseen_gbs[parent]["frame_id"] == row["frame_id"]
        assert row["label_id"] == f"local:{parent}" and row["class_name"] == unseen_gbs[parent]["class_name"]
    # Every unseen GBS proposal on the teacher's grid is rectified exactly once.
    grid = cfg.teacher.model.grid
    on_grid = {p for p, r in unseen_gbs.items() if grid.x_min <= r["x"] < grid.x_max and grid.y_min <= r["y"] < grid.y_max}
    assert on_grid <= {r["parents"][0] for r in local}
    assert all(not r["parents"] for r in refine.filter(pc.equal(refine["source"], "global")).to_pylist())


def _refined(probs, in_range):
    probs = np.asarray(probs, np.float32)
    labels = np.array([CLASS_INDEX["truck"], CLASS_INDEX["bus"], CLASS_INDEX["truck"]])
    boxes = np.tile([10.0, 0, 0, 7, 2.5, 3, 0], (3, 1)) + np.arange(3)[:, None]
    return RefinedBoxes(boxes, probs[np.arange(3), labels], labels, probs, np.asarray(in_range))


def _boxset(scores):
    n = len(scores)
    return Boxes(np.zeros((n, 7)), classes=np.array(["truck", "bus", "truck"][:n], object), scores=np.asarray(scores, float),
                 ids=np.array([f"p{i}" for i in range(n)], object), sources=np.full(n, "gbs", object))


def test_local_rows_class_and_score_options():
    probs = np.zeros((3, len(CLASSES)), np.float32)
    probs[:, CLASS_INDEX["car"]] = 0.9  # seen classes never become a local label
    probs[0, CLASS_INDEX["truck"]], probs[0, CLASS_INDEX["bus"]] = 0.2, 0.6
    probs[1, CLASS_INDEX["bus"]] = 0.5
    refined, gbs = _refined(probs, [True, True, False]), _boxset([0.8, 0.5, 0.9])
    keep_gbs = local_rows("f0", gbs, refined, UNSEEN, RefineConfig(local_class="gbs", local_score="gbs")).to_pylist()
    assert [r["parents"] for r in keep_gbs] == [["p0"], ["p1"]]  # out-of-grid p2 is left to fuse's raw gbs source
    assert [r["class_name"] for r in keep_gbs] == ["truck", "bus"]
    np.testing.assert_allclose([r["score"] for r in keep_gbs], [0.8, 0.5], rtol=1e-6)
    np.testing.assert_allclose([r["x"] for r in keep_gbs], [10.0, 11.0])
    teacher = local_rows("f0", gbs, refined, UNSEEN, RefineConfig(local_class="teacher", local_score="teacher")).to_pylist()
    assert [r["class_name"] for r in teacher] == ["bus", "bus"]
    np.testing.assert_allclose([r["score"] for r in teacher], [0.6, 0.5], rtol=1e-6)
    geo = local_rows("f0", gbs, refined, UNSEEN, RefineConfig(local_class="gbs", local_score="geometric")).to_pylist()
    np.testing.assert_allclose([r["score"] for r in geo], [np.sqrt(0.8 * 0.2), np.sqrt(0.5 * 0.5)], rtol=1e-6)


def test_global_rows_keep_the_best_unseen_detections():
    labels = np.array([CLASS_INDEX[c] for c in ("car", "truck", "bus", "traffic_cone", "truck")])
    det = Detections(np.tile([5.0, 0, 0, 4, 2, 1.5, 0], (5, 1)), np.array([0.9, 0.3, 0.7, 0.05, 0.5], np.float32), labels,
                     np.zeros((5, len(CLASSES)), np.float32), np.full((5, 2), np.nan))
    rows = global_rows("f0", det, UNSEEN, RefineConfig(global_top_k=2, global_min_score=0.1)).to_pylist()
    assert [(r["class_name"], round(r["score"], 2)) for r in rows] == [("bus", 0.7), ("truck", 0.5)]
    assert [r["label_id"] for r in rows] == ["global:f0:0", "global:f0:1"]


def test_heatmap_proposals_round_trip_and_stage_rows(chain_run):
    cfg, run_dir = chain_run
    rng = np.random.default_rng(0)
    probs = rng.uniform(0, 1, (5, len(CLASSES))).astype(np.float32)
    labels = probs.argmax(axis=1)
    props = HeatmapProposals.from_numpy(rng.uniform(-10, 10, (5, 2)), probs, labels, probs.max(axis=1))
    tbl = props.to_table("f0")
    assert tbl.schema.equals(HEATMAP_PROPOSALS)
    back = HeatmapProposals.from_table(tbl)
    for key, value in props.to_numpy().items():
        np.testing.assert_allclose(back.to_numpy()[key], value, rtol=1e-6, atol=1e-6)
    rows = read_stage(run_dir / "teacher_heatmaps")
    frames = read_stage(run_dir / "ingest")["frame_id"].to_pylist()
    per_frame = {f: 0 for f in frames}
    for f in rows["frame_id"].to_pylist():
        per_frame[f] += 1
    assert set(per_frame) == set(frames) and max(per_frame.values()) <= cfg.teacher_heatmaps.k
    arr = HeatmapProposals.from_table(rows)
    np.testing.assert_allclose(arr.probs.numpy()[np.arange(len(arr)), arr.labels.numpy()], arr.scores.numpy(), rtol=1e-6)
