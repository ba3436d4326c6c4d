"""The DAG runs through ``fuse`` with a non-nuScenes vocabulary: KITTI's own class names.

The two real KITTI frames (``tests/fixtures/real/kitti``) with ``classes.vocabulary = "kitti"``,
2D boxes from the dataset's own ``label_2`` annotations (the ``dataset`` backend) and the tiny
teacher of the KITTI example config: every stage keeps KITTI names (GT, detections, proposals,
the teacher's class channels, heatmap probabilities, the pool), and the unseen Cyclist class gets
pseudo labels.
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import tomli_w

from labelfactory.classes import KITTI
from labelfactory.config import load_config
from labelfactory.runtime.runner import Runner
from labelfactory.store.run import RunStore
from tests.conftest import REPO

SEEN = ["Car", "Pedestrian"]
UNSEEN = ["Cyclist", "Van", "Truck"]


def test_kitti_vocabulary_runs_through_fuse(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    example = tomllib.loads((REPO / "configs" / "examples" / "kitti.toml").read_text())
    example["detect2d"] = {"min_score": example["detect2d"]["min_score"], "backend": "dataset"}  # not its file table
    (tmp_path / "kitti.toml").write_text(tomli_w.dumps(example))
    cfg = load_config(tmp_path / "kitti.toml", [
        f'run.dir="{tmp_path / "run"}"', 'classes.vocabulary="kitti"', f"classes.seen={json.dumps(SEEN)}",
        f"classes.unseen={json.dumps(UNSEEN)}",
    ])
    runner = Runner(cfg)
    try:
        runner.run(only=["ingest", "detect2d", "gbs", "match", "teacher", "refine", "fuse", "teacher_heatmaps"])
    finally:
        runner.close()
    store = RunStore(cfg.run.dir)
    names = set(KITTI.classes)

    gt_classes = {b["class_name"] for row in store.read_table("ingest").column("gt").to_pylist() for b in row}
    assert gt_classes == {"Car", "Pedestrian", "Cyclist"}  # the fixture's labelled types, KITTI-named
    assert set(store.read_table("detect2d").column("class_name").to_pylist()) == gt_classes
    assert set(store.read_table("gbs").column("class_name").to_pylist()) <= names

    model = json.loads((store.root / "teacher" / "artifact" / "model.json").read_text())
    assert model["vocabulary"]["classes"] == list(KITTI.classes) and model["unseen_classes"] == UNSEEN

    heatmaps = store.read_table("teacher_heatmaps")
    assert heatmaps.num_rows > 0 and set(heatmaps.column("class_name").to_pylist()) <= names
    assert {len(p) for p in heatmaps.column("probs").to_pylist()} == {len(KITTI.classes)}

    refined = store.read_table("refine")
    assert set(refined.column("class_name").to_pylist()) <= set(UNSEEN)

    pool = store.read_table("fuse")
    classes = np.array(pool.column("class_name").to_pylist(), dtype=object)
    sources = np.array(pool.column("source").to_pylist(), dtype=object)
    assert set(classes[sources == "gt"]) == set(SEEN)
    pseudo = set(classes[sources != "gt"])
    assert "Cyclist" in pseudo and pseudo <= set(UNSEEN)
