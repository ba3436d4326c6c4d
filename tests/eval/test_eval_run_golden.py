"""``labelfactory eval`` on a synthetic run equals nuscenes-devkit 1.2.0 end to end.

``goldens/run_gbs.json`` (``tools/make_eval_goldens.py``) holds the devkit's ``DetectionEval`` of
``labelfactory export --stage gbs --format nuscenes-submission`` of a run of the tiny synthetic
dataset, scored on the dataset's own tables. The test reruns that run, checks its export is the
file the devkit scored, and pins mAP, NDS, every per-class AP and TP error to 1e-9.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from labelfactory.eval.constants import TP_METRICS

from .eval_golden_io import load_golden, nan_array

TOOL = Path(__file__).resolve().parents[2] / "tools" / "make_eval_goldens.py"
TOL = 1e-9


def _tool():
    spec = importlib.util.spec_from_file_location("make_eval_goldens", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def golden_run(tmp_path_factory):
    """(config, golden) of the golden's run, rerun here through its stage."""
    from labelfactory.data.synthetic import generate
    from labelfactory.runtime.runner import Runner

    tool, golden = _tool(), load_golden("run_gbs")
    tmp = tmp_path_factory.mktemp("run_golden")
    generate(tmp / "dataset", **golden["dataset"])
    cfg = tool.run_config(tmp / "dataset", tmp / "run")
    runner = Runner(cfg)
    try:
        runner.run(until=golden["stage"])
    finally:
        runner.close()
    return cfg, golden


def _close(ours: float, devkit, what: str) -> None:
    devkit = math.nan if devkit is None else devkit
    assert (math.isnan(ours) and math.isnan(devkit)) or abs(ours - devkit) <= TOL, f"{what}: {ours} vs devkit {devkit}"


def test_the_export_is_the_file_the_devkit_scored(golden_run, tmp_path):
    from labelfactory.eval.export import load_submission
    from labelfactory.export import export_stage

    cfg, golden = golden_run
    results = load_submission(export_stage(cfg, golden["stage"], "nuscenes-submission", tmp_path)[0])["results"]
    assert list(results) == list(golden["results"]), "the run's frames are not the golden's"
    for token, boxes in golden["results"].items():
        ours = results[token]
        assert [b["detection_name"] for b in ours] == [b["detection_name"] for b in boxes], token
        assert [b["attribute_name"] for b in ours] == [b["attribute_name"] for b in boxes], token
        for key in ("translation", "size", "rotation", "velocity", "detection_score"):
            np.testing.assert_allclose(nan_array([b[key] for b in ours]), nan_array([b[key] for b in boxes]),
                                       rtol=0, atol=TOL, err_msg=f"{token} {key}: the run differs from the golden's")


def test_eval_equals_the_devkit(golden_run, tmp_path):
    from labelfactory.eval.run import eval_stage

    cfg, golden = golden_run
    metrics, paths = eval_stage(cfg, golden["stage"], tmp_path)
    dev = golden["devkit"]["metrics"]
    _close(metrics.mean_ap, dev["mean_ap"], "mAP")
    _close(metrics.nd_score, dev["nd_score"], "NDS")
    assert set(dev["label_aps"]) == set(metrics.label_aps)
    for c, aps in dev["label_aps"].items():
        assert len(aps) == 4
        for th, ap in aps.items():
            _close(metrics.label_aps[c][float(th)], ap, f"AP {c} @ {th} m")
        for m in TP_METRICS:
            _close(metrics.label_tp_errors[c][m], dev["label_tp_errors"][c][m], f"{m} {c}")
    for m in TP_METRICS:
        _close(metrics.tp_errors[m], dev["tp_errors"][m], f"mean {m}")
        _close(metrics.tp_scores[m], dev["tp_scores"][m], f"score {m}")
    assert paths["json"].exists()


def test_the_golden_is_not_trivial(golden_run):
    """The run exercises what the devkit does differently from a LiDAR-frame score: a LiDAR tilted
    against global z, matches of several classes, measured attribute errors."""
    from labelfactory.store.run import RunStore

    cfg, golden = golden_run
    frames = RunStore(cfg.run.dir).read_table("ingest")
    l2e = np.asarray(frames.column("lidar2ego")[0].as_py()).reshape(4, 4)
    e2g = np.asarray(frames.column("ego2global")[0].as_py()).reshape(4, 4)
    assert abs((e2g @ l2e)[2, 2]) < 1 - 1e-6, "the LiDAR is not tilted: global and LiDAR-frame scores would agree"
    dev = golden["devkit"]["metrics"]
    assert sum(ap > 0 for ap in dev["mean_dist_aps"].values()) >= 3
    assert 0 < dev["tp_errors"]["attr_err"] < 1


def test_ingest_gt_back_in_the_global_frame_is_the_tables_gt(golden_run):
    """Without tables (other dataset kinds) GT is the ingest GT taken back to the global frame:
    the tables' boxes up to the float32 storage of the run."""
    from labelfactory.data.rows import gt_table
    from labelfactory.eval.nuscenes_gt import load_table_gt
    from labelfactory.eval.run import table_dir_of
    from labelfactory.eval.run_boxes import ingest_gt_boxes
    from labelfactory.geometry.boxes import normalize_yaw
    from labelfactory.store.run import RunStore

    cfg, _ = golden_run
    frames = RunStore(cfg.run.dir).read_table("ingest")
    ours = ingest_gt_boxes(frames, gt_table(frames))
    tables, _, _ = load_table_gt(table_dir_of(cfg.dataset), frames.column("frame_id").to_pylist())
    by_frame = {s: np.flatnonzero(tables.sample == s) for s in tables.samples()}
    rows = np.concatenate([by_frame.get(s, []) for s in ours.samples()]).astype(int)  # ingest's frame order
    assert len(ours) == len(tables) > 50 and (ours.name == tables.name[rows]).all()
    np.testing.assert_allclose(ours.translation, tables.translation[rows], rtol=0, atol=5e-4)
    np.testing.assert_allclose(ours.ego_translation, tables.ego_translation[rows], rtol=0, atol=5e-4)
    np.testing.assert_allclose(ours.size, tables.size[rows], rtol=1e-6)
    np.testing.assert_allclose(normalize_yaw(ours.yaw - tables.yaw[rows]), 0, atol=1e-5)
    known = np.isfinite(tables.velocity[rows]).all(axis=1)
    assert known.any() and (np.isnan(ours.velocity[~known])).all()
    np.testing.assert_allclose(ours.velocity[known], tables.velocity[rows][known], rtol=0, atol=1e-4)
    assert (ours.num_pts == tables.num_pts[rows]).all()
    assert (ours.attribute == tables.attribute[rows]).all() and len(set(ours.attribute)) >= 4


def test_ingest_gt_scores_the_attribute_error_as_the_tables(golden_run):
    """Without tables, GT attributes come from the ingest rows: the AAE is measured (not 1 by
    construction) and equals the tables' (the devkit's) per class."""
    from labelfactory.eval.run import eval_tables
    from labelfactory.store.run import RunStore

    cfg, golden = golden_run
    store = RunStore(cfg.run.dir)
    frames, pred = store.read_table("ingest"), store.read_table(golden["stage"])
    ours, tables = eval_tables(frames, pred), eval_tables(frames, pred, dataset=cfg.dataset)
    assert 0 < ours.tp_errors["attr_err"] < 1
    for c, errs in tables.label_tp_errors.items():
        _close(ours.label_tp_errors[c]["attr_err"], errs["attr_err"], f"attr_err {c}")
