#!/usr/bin/env python3
"""Regenerate ``tests/eval/goldens/*.json`` with the real nuscenes-devkit 1.2.0.

    python3 tools/make_eval_goldens.py [--venv build/devkit-venv] [--out tests/eval/goldens]

The devkit pins ``numpy<2``, so it cannot live in the project environment. This script creates a
throwaway virtual environment (``python3 -m venv`` + ``pip install nuscenes-devkit==1.2.0``) when
``--venv`` does not exist yet, then re-runs itself inside it. There it computes, with the
devkit's own code (``EvalBoxes``/``DetectionBox``, ``load_prediction``, ``add_center_dist``,
``filter_eval_boxes``, ``accumulate``, ``calc_ap``, ``calc_tp``, ``DetectionEval.evaluate``):

* ``devkit_mock.json``: the devkit's unit test ``test_algo.py::test_nd_score`` (its own
  ``_mock_results`` generator, ``random.seed(42); np.random.seed(42)``) -> NDS
  0.08606662159639042, with a fingerprint of the generated boxes so the test can check its port
  of the generator reproduces the same random stream;
* ``fuzz_<k>.json``: randomised scenes (inputs stored) with many score ties (rounded scores,
  scores copied across samples), NaN GT/prediction velocities, empty attributes, matches placed
  just inside/outside the thresholds, equidistant GT pairs, class-range and ``num_pts == 0``
  filtering, bike racks, barrier half-turn flips, classes without GT or without predictions.
* ``run_gbs.json``: a small synthetic *run* end to end. The outer process (the project's Python,
  run this script with it: ``.venv/bin/python tools/make_eval_goldens.py``) generates the tiny
  synthetic dataset of the tests (:data:`RUN_DATASET`), runs it through ``gbs`` and writes
  ``labelfactory export --stage gbs --format nuscenes-submission``; the devkit then runs
  ``DetectionEval`` on the dataset's own tables with a custom split of all its scenes (1.2.0 reads
  it from ``<dataroot>/<version>/splits.json``). Stored: the submission's results and the devkit's
  metrics; ``tests/eval/test_eval_run_golden.py`` reruns the same run and pins that
  ``labelfactory eval`` equals them. ``--no-run`` skips it (e.g. from a Python without the project).

CI never runs this; tests only read the stored files. NaN is stored as JSON ``null``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

DEVKIT_VERSION = "1.2.0"
REPO = Path(__file__).resolve().parents[1]
CLASSES = ["car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle",
           "traffic_cone", "barrier"]
SIZE_WLH = {  # rough (w, l, h) per class, only to make plausible fixtures
    "car": (1.9, 4.6, 1.7), "truck": (2.5, 7.0, 3.0), "bus": (2.9, 10.5, 3.5), "trailer": (2.9, 12.0, 3.9),
    "construction_vehicle": (2.8, 6.4, 3.2), "pedestrian": (0.7, 0.7, 1.8), "motorcycle": (0.8, 2.1, 1.5),
    "bicycle": (0.6, 1.7, 1.3), "traffic_cone": (0.4, 0.4, 1.0), "barrier": (2.5, 0.5, 1.0),
}
THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
#: ``labelfactory.data.synthetic.generate`` arguments of the run golden (the tests' tiny dataset).
RUN_DATASET = dict(frames=12, scenes=3, seed=7, width=200, height=112)
RUN_VERSION = "v1.0-synthetic"
RUN_STAGE = "gbs"
RUN_SPLIT = "labelfactory_run"


# ---------------------------------------------------------------------------------------------
# outer process: make the venv, re-exec inside it
# ---------------------------------------------------------------------------------------------
def ensure_venv(venv: Path) -> Path:
    python = venv / "bin" / "python"
    if not python.exists():
        print(f"creating {venv} with nuscenes-devkit=={DEVKIT_VERSION} ...", flush=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "-q", f"nuscenes-devkit=={DEVKIT_VERSION}"], check=True)
    return python


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--venv", type=Path, default=REPO / "build" / "devkit-venv")  # build/ is git-ignored
    parser.add_argument("--out", type=Path, default=REPO / "tests" / "eval" / "goldens")
    parser.add_argument("--no-run", action="store_true", help="skip run_gbs.json (needs the project's Python)")
    parser.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--run-root", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if not args.inside:
        python = ensure_venv(args.venv)
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [str(python), str(Path(__file__).resolve()), "--inside", "--out", str(args.out)]
            if not args.no_run:
                cmd += ["--run-root", str(make_run(Path(tmp)))]
            raise SystemExit(subprocess.run(cmd, env=env).returncode)
    generate(args.out)
    if args.run_root:
        write(args.out / "run_gbs.json", run_golden(args.run_root))


def run_config(dataset_root: Path, run_dir: Path):
    """The config of the golden run (also what the test builds)."""
    from labelfactory.config import load_config

    return load_config(None, [f'run.dir="{run_dir}"', "run.shard_size=4", 'dataset.kind="nuscenes"',
                              f'dataset.root="{dataset_root}"', f'dataset.version="{RUN_VERSION}"'])


def make_run(tmp: Path) -> Path:
    """Outer process: dataset + run through ``gbs`` + the submission export under ``tmp``; returns
    ``tmp`` (``dataset/`` with ``splits.json``, ``results.json``)."""
    sys.path.insert(0, str(REPO))
    from labelfactory.data.synthetic import generate as generate_dataset
    from labelfactory.export import export_stage
    from labelfactory.runtime.runner import Runner
    from labelfactory.store.run import RunStore

    root = tmp / "dataset"
    generate_dataset(root, **RUN_DATASET)
    cfg = run_config(root, tmp / "run")
    runner = Runner(cfg)
    try:
        runner.run(until=RUN_STAGE)
    finally:
        runner.close()
    paths = export_stage(cfg, RUN_STAGE, "nuscenes-submission", tmp / "export")
    (tmp / "results.json").write_bytes(paths[0].read_bytes())
    scenes = sorted(set(RunStore(cfg.run.dir).read_table("ingest").column("scene_id").to_pylist()))
    (root / RUN_VERSION / "splits.json").write_text(json.dumps({RUN_SPLIT: scenes}))
    return tmp


# ---------------------------------------------------------------------------------------------
# inner process (devkit venv)
# ---------------------------------------------------------------------------------------------
def run_golden(tmp: Path) -> dict:
    """The devkit's ``DetectionEval`` of ``tmp/results.json`` on the tables under ``tmp/dataset``."""
    from nuscenes import NuScenes
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    nusc = NuScenes(version=RUN_VERSION, dataroot=str(tmp / "dataset"), verbose=False)
    scene_names = {s["token"]: s["name"] for s in nusc.scene}
    split = json.loads((tmp / "dataset" / RUN_VERSION / "splits.json").read_text())[RUN_SPLIT]
    assert sorted(split) == sorted(scene_names.values()), "the run's scenes are not the dataset's scenes"
    with tempfile.TemporaryDirectory() as out:
        evaluator = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(tmp / "results.json"),
                                  eval_set=RUN_SPLIT, output_dir=out, verbose=False)
        metrics, _ = evaluator.evaluate()
        n_gt, n_pred = len(evaluator.gt_boxes.all), len(evaluator.pred_boxes.all)
    return {
        "description": f"labelfactory export --stage {RUN_STAGE} --format nuscenes-submission of a run of the "
                       f"synthetic dataset {RUN_DATASET}, scored by DetectionEval (custom split of all scenes)",
        "environment": environment(),
        "dataset": RUN_DATASET,
        "stage": RUN_STAGE,
        "scenes": split,
        "results": json.loads((tmp / "results.json").read_text())["results"],
        "filtered_counts": {"gt": n_gt, "pred": n_pred},
        "devkit": {"metrics": metrics_payload(metrics)},
    }

def clean(obj):
    """JSON-safe copy: NaN -> None, numpy scalars -> Python, dict keys -> str."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return None if math.isnan(obj) else float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    return obj


def write(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(clean(payload), separators=(",", ":"), allow_nan=False)
    path.write_text(text + "\n")
    print(f"wrote {path} ({len(text) / 1024:.0f} KiB)")


def environment() -> dict:
    import numpy as np

    return {"nuscenes_devkit": DEVKIT_VERSION, "numpy": np.__version__, "python": sys.version.split()[0]}


def generate(out: Path) -> None:
    write(out / "devkit_mock.json", devkit_mock())
    specs = [
        dict(seed=101, n_samples=12, score_step=0.1, note="scores rounded to 0.1, shuffled results order"),
        dict(seed=202, n_samples=12, score_step=0.1, drop_gt_class="trailer", drop_pred_class="construction_vehicle",
             note="a class without GT (trailer) and one without predictions (construction_vehicle)"),
        dict(seed=303, n_samples=14, score_step=0.05, tilt=0.08, note="tilted rotations (quaternion_yaw), 0.05 ties"),
        dict(seed=404, n_samples=10, score_step=0.25, dup_scores=0.4, note="coarse scores copied across samples"),
        dict(seed=505, n_samples=12, score_step=0.1, nan_pred_vel=0.3, note="many NaN prediction velocities"),
        dict(seed=606, n_samples=16, score_step=0.1, dense=True, note="dense scenes, crowded equidistant GT"),
    ]
    for k, spec in enumerate(specs):
        write(out / f"fuzz_{k}.json", fuzz_fixture(k, with_curves=k in (0, 3), **spec))


def md_payload(md) -> dict:
    return {k: getattr(md, k) for k in ("precision", "confidence", "trans_err", "vel_err", "scale_err",
                                        "orient_err", "attr_err")}


def metrics_payload(metrics) -> dict:
    s = metrics.serialize()
    return {k: s[k] for k in ("label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors", "tp_scores",
                              "nd_score")}


def devkit_mock() -> dict:
    import random

    import numpy as np
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.utils import center_distance, quaternion_yaw
    from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
    from nuscenes.eval.detection.constants import TP_METRICS
    from nuscenes.eval.detection.data_classes import DetectionMetricDataList, DetectionMetrics
    from nuscenes.eval.detection.tests.test_algo import TestAlgo
    from pyquaternion import Quaternion

    cfg = config_factory("detection_cvpr_2019")
    random.seed(42)
    np.random.seed(42)
    mdl = DetectionMetricDataList()
    fingerprint = {}
    for class_name in cfg.class_names:
        gt, pred = TestAlgo._mock_results(30, 3, 25, class_name)
        fp = {}
        for label, boxes in (("gt", gt.all), ("pred", pred.all)):
            fp[label] = {
                "count": len(boxes),
                "translation_sum": float(np.sum([b.translation for b in boxes])),
                "size_sum": float(np.sum([b.size for b in boxes])),
                "rotation_sum": float(np.sum([b.rotation for b in boxes])),
                "velocity_sum": float(np.sum([b.velocity for b in boxes])),
                "score_sum": float(np.sum([b.detection_score for b in boxes])),
                "ego_sum": float(np.sum([b.ego_translation for b in boxes])),
                "attributes_sha256": hashlib.sha256("|".join(b.attribute_name for b in boxes).encode()).hexdigest(),
                "yaw_sum": float(np.sum([quaternion_yaw(Quaternion(b.rotation)) for b in boxes])),
                "yaw_head": [quaternion_yaw(Quaternion(b.rotation)) for b in boxes[:20]],
                "first": boxes[0].serialize(),
            }
        fingerprint[class_name] = fp
        for dist_th in cfg.dist_ths:
            mdl.set(class_name, dist_th, accumulate(gt, pred, class_name, center_distance, 2))

    metrics = DetectionMetrics(cfg)
    for class_name in cfg.class_names:
        for dist_th in cfg.dist_ths:
            metrics.add_label_ap(class_name, dist_th, calc_ap(mdl[(class_name, dist_th)], cfg.min_recall,
                                                              cfg.min_precision))
        for metric_name in TP_METRICS:
            metric_data = mdl[(class_name, cfg.dist_th_tp)]
            if class_name in ["traffic_cone"] and metric_name in ["attr_err", "vel_err", "orient_err"]:
                tp = np.nan
            elif class_name in ["barrier"] and metric_name in ["attr_err", "vel_err"]:
                tp = np.nan
            else:
                tp = calc_tp(metric_data, cfg.min_recall, metric_name)
            metrics.add_label_tp(class_name, metric_name, tp)
    assert metrics.nd_score == 0.08606662159639042, metrics.nd_score
    return {
        "description": "nuscenes-devkit tests/test_algo.py::test_nd_score (every threshold accumulated at 2 m)",
        "environment": environment(),
        "fingerprint": fingerprint,
        "metrics": metrics_payload(metrics),
        "metric_data": {c: md_payload(mdl[(c, 2.0)]) for c in cfg.class_names},
    }


# ----------------------------------------------------------------------------- fuzz fixtures
REL_ATTRIBUTES = {
    "pedestrian": ["pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"],
    "bicycle": ["cycle.with_rider", "cycle.without_rider"],
    "motorcycle": ["cycle.with_rider", "cycle.without_rider"],
    "barrier": [], "traffic_cone": [],
}
for _c in ["car", "bus", "construction_vehicle", "trailer", "truck"]:
    REL_ATTRIBUTES[_c] = ["vehicle.moving", "vehicle.parked", "vehicle.stopped"]


def quat(yaw: float, tilt_x: float = 0.0, tilt_y: float = 0.0) -> list[float]:
    from pyquaternion import Quaternion

    q = Quaternion(axis=[0, 0, 1], radians=yaw)
    if tilt_x or tilt_y:
        q = q * Quaternion(axis=[1, 0, 0], radians=tilt_x) * Quaternion(axis=[0, 1, 0], radians=tilt_y)
    return [float(v) for v in q.elements]


def fuzz_fixture(k: int, seed: int, n_samples: int, score_step: float, note: str, tilt: float = 0.0,
                 drop_gt_class: str | None = None, drop_pred_class: str | None = None, dup_scores: float = 0.1,
                 nan_pred_vel: float = 0.05, dense: bool = False, with_curves: bool = False) -> dict:
    import numpy as np

    rng = np.random.default_rng(seed)
    r6 = lambda v: round(float(v), 6)  # noqa: E731  (short decimals keep the JSON small)
    samples = [f"s{k}-{i:02d}-{rng.integers(16 ** 6):06x}" for i in range(n_samples)]
    ego = {s: [r6(rng.uniform(300, 500)), r6(rng.uniform(1000, 1200)), 0.0] for s in samples}
    gt_rows, pred_by_sample, racks = [], {s: [] for s in samples}, {}
    score_pool: list[float] = []

    def rnd_score() -> float:
        if score_pool and rng.random() < dup_scores:
            return float(score_pool[rng.integers(len(score_pool))])
        v = round(round(float(rng.random()) / score_step) * score_step, 6)
        score_pool.append(v)
        return v

    def make_pred(s, name, centre, size, yaw, vel, gt_attr) -> dict:
        attrs = REL_ATTRIBUTES[name]
        attr = "" if not attrs or rng.random() < 0.1 else (gt_attr if gt_attr and rng.random() < 0.6 else
                                                           attrs[rng.integers(len(attrs))])
        v = [math.nan, math.nan] if rng.random() < nan_pred_vel else [r6(vel[0]), r6(vel[1])]
        tx, ty = (rng.normal(0, tilt, 2) if tilt else (0.0, 0.0))
        return {"sample_token": s, "translation": [round(float(c), 9) for c in centre], "size": [r6(x) for x in size],
                "rotation": quat(yaw, tx, ty), "velocity": v, "detection_name": name,
                "detection_score": rnd_score(), "attribute_name": attr}

    n_gt_mean = 22 if dense else 13
    for s in samples:
        ex, ey, _ = ego[s]
        sample_gt = []
        for _ in range(int(rng.poisson(n_gt_mean))):
            name = CLASSES[rng.integers(len(CLASSES))]
            r, a = rng.uniform(0, 58), rng.uniform(-np.pi, np.pi)
            centre = [r6(ex + r * np.cos(a)), r6(ey + r * np.sin(a)), r6(rng.uniform(0, 2))]
            w, l, h = (x * float(rng.lognormal(0, 0.15)) for x in SIZE_WLH[name])
            yaw = float(rng.uniform(-np.pi, np.pi))
            vel = [math.nan, math.nan] if rng.random() < 0.2 else [r6(v) for v in rng.normal(0, 3, 2)]
            attrs = REL_ATTRIBUTES[name]
            attr = "" if not attrs or rng.random() < 0.1 else attrs[rng.integers(len(attrs))]
            sample_gt.append({"sample_token": s, "translation": centre, "size": [r6(w), r6(l), r6(h)],
                              "yaw": yaw, "velocity": vel, "detection_name": name, "attribute_name": attr,
                              "num_pts": 0 if rng.random() < 0.1 else int(rng.geometric(0.05))})
        # equidistant GT pairs: two same-class boxes mirrored about a prediction at +-1 m along x
        for _ in range(3 if dense else 1):
            name = CLASSES[rng.integers(len(CLASSES))]
            # dyadic centres: cx - (cx - 1) == (cx + 1) - cx exactly, so the two GT are truly tied
            cx, cy = (round((e + rng.uniform(-20, 20)) * 64) / 64 for e in (ex, ey))
            for dx in (-1.0, 1.0):
                w, l, h = SIZE_WLH[name]
                sample_gt.append({"sample_token": s, "translation": [cx + dx, cy, 1.0], "size": [w, l, h],
                                  "yaw": 0.3, "velocity": [1.0, 0.0], "detection_name": name,
                                  "attribute_name": "", "num_pts": 5})
            pred_by_sample[s].append(make_pred(s, name, [cx, cy, 1.0], SIZE_WLH[name], 0.3, [1.0, 0.0], ""))
        # bike racks with cycles inside / just outside
        if rng.random() < 0.4:
            rack_centre = [r6(ex + rng.uniform(-25, 25)), r6(ey + rng.uniform(-25, 25)), 0.5]
            rack_yaw = float(rng.uniform(-np.pi, np.pi))
            rack = {"translation": rack_centre, "size": [2.0, 6.0, 1.5], "rotation": quat(rack_yaw)}
            racks[s] = [rack]
            c, sn = math.cos(rack_yaw), math.sin(rack_yaw)
            for along, inside in ((1.5, True), (-2.0, True), (3.6, False)):
                name = ("bicycle", "motorcycle")[int(rng.integers(2))]
                centre = [r6(rack_centre[0] + along * c), r6(rack_centre[1] + along * sn), 0.6]
                sample_gt.append({"sample_token": s, "translation": centre, "size": list(SIZE_WLH[name]),
                                  "yaw": rack_yaw, "velocity": [0.0, 0.0], "detection_name": name,
                                  "attribute_name": "cycle.without_rider", "num_pts": 12})
                pred_by_sample[s].append(make_pred(s, name, [centre[0] + 0.1, centre[1], 0.6], SIZE_WLH[name],
                                                   rack_yaw, [0.0, 0.0], "cycle.without_rider"))
        # predictions around the GT
        for g in sample_gt:
            if rng.random() > 0.8:
                continue
            for _dup in range(2 if rng.random() < 0.1 else 1):
                mode = rng.random()
                if mode < 0.45:
                    off = rng.normal(0, 0.35, 2)
                else:  # just inside / outside a threshold
                    th = THRESHOLDS[rng.integers(len(THRESHOLDS))]
                    radius = th + (1 if rng.random() < 0.5 else -1) * (1e-6 if rng.random() < 0.5 else 1e-3)
                    a = rng.uniform(-np.pi, np.pi)
                    off = radius * np.array([np.cos(a), np.sin(a)])
                name = g["detection_name"]
                if rng.random() < 0.08:
                    name = CLASSES[rng.integers(len(CLASSES))]  # class confusion
                centre = [g["translation"][0] + float(off[0]), g["translation"][1] + float(off[1]),
                          g["translation"][2] + float(rng.normal(0, 0.2))]
                size = [x * float(rng.lognormal(0, 0.1)) for x in g["size"]]
                yaw = g["yaw"] + float(rng.normal(0, 0.2)) + (np.pi if rng.random() < 0.15 else 0.0)
                gv = g["velocity"]
                vel = rng.normal(0, 2, 2) if math.isnan(gv[0]) else np.array(gv) + rng.normal(0, 0.5, 2)
                pred_by_sample[s].append(make_pred(s, name, centre, size, yaw, vel, g["attribute_name"]))
        for _ in range(int(rng.poisson(8 if dense else 5))):  # background false positives
            name = CLASSES[rng.integers(len(CLASSES))]
            r, a = rng.uniform(0, 60), rng.uniform(-np.pi, np.pi)
            centre = [r6(ex + r * np.cos(a)), r6(ey + r * np.sin(a)), 1.0]
            pred_by_sample[s].append(make_pred(s, name, centre, SIZE_WLH[name], float(rng.uniform(-3, 3)),
                                               rng.normal(0, 2, 2), ""))
        gt_rows.extend(sample_gt)
        rng.shuffle(pred_by_sample[s])

    if drop_gt_class:
        gt_rows = [g for g in gt_rows if g["detection_name"] != drop_gt_class]
    if drop_pred_class:
        pred_by_sample = {s: [p for p in ps if p["detection_name"] != drop_pred_class] for s, ps in pred_by_sample.items()}
    empty = samples[int(rng.integers(len(samples)))]
    pred_by_sample[empty] = []  # a sample without predictions (still listed in the results)
    results_order = [samples[i] for i in rng.permutation(len(samples))]
    results = {s: pred_by_sample[s] for s in results_order}
    for g in gt_rows:
        g["rotation"] = quat(g.pop("yaw"), *((rng.normal(0, tilt, 2)) if tilt else (0.0, 0.0)))
    outputs = run_devkit(samples, ego, gt_rows, results, racks, with_curves)
    return {
        "description": note,
        "environment": environment(),
        "seed": seed,
        "samples": samples,
        "ego_position": ego,
        "bike_racks": racks,
        "gt": gt_rows,
        "results": results,
        **outputs,
    }


class _StubNuScenes:
    """The four tables ``add_center_dist`` and ``filter_eval_boxes`` read, in memory."""

    def __init__(self, samples, ego, racks):
        self.tables = {"sample": {}, "sample_data": {}, "ego_pose": {}, "sample_annotation": {}}
        for s in samples:
            anns = []
            for i, rack in enumerate(racks.get(s, [])):
                token = f"{s}-rack{i}"
                self.tables["sample_annotation"][token] = {"category_name": "static_object.bicycle_rack", **rack}
                anns.append(token)
            self.tables["sample"][s] = {"token": s, "anns": anns, "data": {"LIDAR_TOP": f"{s}-lidar"}}
            self.tables["sample_data"][f"{s}-lidar"] = {"ego_pose_token": f"{s}-pose"}
            self.tables["ego_pose"][f"{s}-pose"] = {"translation": ego[s]}

    def get(self, table, token):
        return self.tables[table][token]


def run_devkit(samples, ego, gt_rows, results, racks, with_curves: bool) -> dict:
    from types import SimpleNamespace

    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes, load_prediction
    from nuscenes.eval.common.utils import quaternion_yaw
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.eval.detection.evaluate import DetectionEval
    from pyquaternion import Quaternion

    cfg = config_factory("detection_cvpr_2019")
    nusc = _StubNuScenes(samples, ego, racks)
    gt = EvalBoxes()
    for s in samples:
        gt.add_boxes(s, [DetectionBox(sample_token=s, translation=tuple(g["translation"]), size=tuple(g["size"]),
                                      rotation=tuple(g["rotation"]), velocity=tuple(g["velocity"]),
                                      num_pts=g["num_pts"], detection_name=g["detection_name"],
                                      attribute_name=g["attribute_name"])
                         for g in gt_rows if g["sample_token"] == s])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "results.json"
        meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
        path.write_text(json.dumps({"meta": meta, "results": results}))
        pred, _ = load_prediction(str(path), cfg.max_boxes_per_sample, DetectionBox)
    assert set(pred.sample_tokens) == set(gt.sample_tokens)
    gt, pred = add_center_dist(nusc, gt), add_center_dist(nusc, pred)
    gt_all, pred_all = list(gt.all), list(pred.all)
    gt_f = filter_eval_boxes(nusc, gt, cfg.class_range)
    pred_f = filter_eval_boxes(nusc, pred, cfg.class_range)
    gt_kept, pred_kept = {id(b) for b in gt_f.all}, {id(b) for b in pred_f.all}
    metrics, mdl = DetectionEval.evaluate(SimpleNamespace(cfg=cfg, gt_boxes=gt_f, pred_boxes=pred_f, verbose=False))
    return {
        "devkit": {
            "gt_yaw": [quaternion_yaw(Quaternion(b.rotation)) for b in gt_all],
            "pred_yaw": [quaternion_yaw(Quaternion(b.rotation)) for b in pred_all],
            "gt_keep": [int(id(b) in gt_kept) for b in gt_all],
            "pred_keep": [int(id(b) in pred_kept) for b in pred_all],
            "metrics": metrics_payload(metrics),
            "metric_data": {f"{c}:2.0": md_payload(mdl[(c, 2.0)]) for c in cfg.class_names} if with_curves else {},
        }
    }


if __name__ == "__main__":
    main()
