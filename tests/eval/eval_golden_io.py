"""Readers for the devkit goldens in ``tests/eval/goldens`` (written by tools/make_eval_goldens.py)."""

from __future__ import annotations

import json
import random
from functools import lru_cache
from pathlib import Path

import numpy as np

from labelfactory.classes import CLASSES
from labelfactory.eval import EvalBoxes, with_ego_translation
from labelfactory.eval.nuscenes_gt import annotation_boxes
from labelfactory.geometry.rotations import quaternion_yaw

GOLDENS = Path(__file__).parent / "goldens"
FUZZ_NAMES = sorted(p.stem for p in GOLDENS.glob("fuzz_*.json"))


@lru_cache(maxsize=None)
def load_golden(name: str) -> dict:
    return json.loads((GOLDENS / f"{name}.json").read_text())


def nan_array(values) -> np.ndarray:
    """JSON lists with ``null`` for NaN -> float array."""
    return np.array(values, dtype=object).astype(float) if np.size(values) else np.zeros(0)


def fuzz_inputs(golden: dict, yaw_source: str = "devkit"):
    """``gt``, ``pred`` EvalBoxes (rows in devkit order, ego translation set) and bike racks.

    ``yaw_source``: "devkit" uses the devkit's stored ``quaternion_yaw`` of every box (isolates
    the metric); "ours" converts the stored quaternions with labelfactory's ``quaternion_yaw``.
    """
    preds = [box for boxes in golden["results"].values() for box in boxes]
    gt = EvalBoxes.from_records(golden["gt"], source="golden gt")
    pred = EvalBoxes.from_records(preds, source="golden pred")
    if yaw_source == "devkit":
        gt = _with_yaw(gt, nan_array(golden["devkit"]["gt_yaw"]))
        pred = _with_yaw(pred, nan_array(golden["devkit"]["pred_yaw"]))
    ego = {s: np.array(v) for s, v in golden["ego_position"].items()}
    gt, pred = with_ego_translation(gt, ego), with_ego_translation(pred, ego)
    racks = {s: annotation_boxes(rs) for s, rs in golden["bike_racks"].items()}
    return gt, pred, racks


def _with_yaw(boxes: EvalBoxes, yaw: np.ndarray) -> EvalBoxes:
    cols = {f: getattr(boxes, f) for f in ("sample", "name", "translation", "size", "velocity", "attribute",
                                           "score", "num_pts", "ego_translation")}
    return EvalBoxes(yaw=yaw, **cols, source=boxes.source)


# ------------------------------------------------------------------ the devkit's mock generator
REL_ATTRIBUTES = {
    "pedestrian": ["pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"],
    "bicycle": ["cycle.with_rider", "cycle.without_rider"],
    "motorcycle": ["cycle.with_rider", "cycle.without_rider"],
    **{c: ["vehicle.moving", "vehicle.parked", "vehicle.stopped"]
       for c in ("car", "bus", "construction_vehicle", "trailer", "truck")},
    "barrier": [],
    "traffic_cone": [],
}


def devkit_mock_results(py_rng: random.Random, np_rng: np.random.RandomState, nsamples: int, ngt: int,
                        npred: int, detection_name: str) -> tuple[dict, dict]:
    """Port of ``nuscenes/eval/detection/tests/test_algo.py::TestAlgo._mock_results``.

    Draws from the two random streams in the devkit's exact order (``DetectionBox`` keyword
    arguments are evaluated left to right) and returns ``(gt, pred)`` as dicts of columns.
    """

    def random_attr() -> str:
        rel = REL_ATTRIBUTES[detection_name]
        return rel[np_rng.randint(0, len(rel))] if rel else ""

    def boxes(n_per_sample: int, spread: float) -> dict:
        cols = {k: [] for k in ("sample", "translation", "size", "rotation", "velocity", "score", "attribute", "ego")}
        for sample_itt in range(nsamples):
            for _ in range(n_per_sample):
                xy = np_rng.rand(2) * spread
                cols["sample"].append(str(sample_itt))
                cols["translation"].append((xy[0], xy[1], 0.0))
                cols["size"].append(np_rng.rand(3) * 4)
                cols["rotation"].append(np_rng.rand(4))
                cols["velocity"].append(np_rng.rand(3)[:2] * 4)
                cols["score"].append(py_rng.random())
                cols["attribute"].append(random_attr())
                cols["ego"].append((py_rng.random() * 10, 0, 0))
        return cols

    gt = boxes(ngt, 15)
    pred = boxes(npred, 10)
    return gt, pred


def mock_to_eval_boxes(cols: dict, detection_name: str) -> EvalBoxes:
    rotation = np.array(cols["rotation"])
    return EvalBoxes(
        sample=cols["sample"],
        name=[detection_name] * len(cols["sample"]),
        translation=np.array(cols["translation"]),
        size=np.array(cols["size"]),
        yaw=quaternion_yaw(rotation),
        velocity=np.array(cols["velocity"]),
        attribute=cols["attribute"],
        score=np.array(cols["score"]),
        ego_translation=np.array(cols["ego"], dtype=float),
        source=f"devkit mock {detection_name}",
    )


def mock_class_boxes() -> dict[str, tuple[EvalBoxes, EvalBoxes, dict, dict]]:
    """The devkit's ``test_nd_score`` boxes per class: ``{class: (gt, pred, gt_cols, pred_cols)}``."""
    py_rng, np_rng = random.Random(42), np.random.RandomState(42)
    out = {}
    for c in CLASSES:
        g, p = devkit_mock_results(py_rng, np_rng, 30, 3, 25, c)
        out[c] = (mock_to_eval_boxes(g, c), mock_to_eval_boxes(p, c), g, p)
    return out
