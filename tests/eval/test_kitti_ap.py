"""KITTI AP_R40 against hand-computed cases (the rules of kitti_object_eval_python)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from labelfactory.errors import DataError
from labelfactory.eval.kitti import evaluate_kitti, kitti_table
from labelfactory.eval.kitti_labels import KittiLabels, parse_kitti_labels

# type truncated occluded alpha x1 y1 x2 y2 h w l x y z ry [score]
CAR_HWL = (1.5, 1.8, 4.0)
PED_HWL = (1.8, 0.6, 0.8)


def line(kind="Car", z=10.0, hwl=CAR_HWL, dx=0.0, dy=0.0, height_px=60.0, trunc=0.0, occ=0, score=None) -> str:
    h, w, l = hwl
    fields = [kind, f"{trunc}", f"{occ}", "0", "100", "100", "200", f"{100 + height_px}", f"{h}", f"{w}", f"{l}",
              f"{dx}", f"{1.6 + dy}", f"{z}", "0"]
    return " ".join(fields + ([] if score is None else [f"{score}"]))


def labels(lines: list[str]) -> KittiLabels:
    return parse_kitti_labels("\n".join(lines))


def cars(n: int, **kw) -> list[str]:
    """``n`` non-overlapping objects 5 m apart along the camera z axis."""
    return [line(z=10.0 + 5.0 * k, **kw) for k in range(n)]


def scored(gt_lines: list[str], scores, **kw) -> list[str]:
    return [line(kind=g.split()[0], z=float(g.split()[13]), score=s, **kw) for g, s in zip(gt_lines, scores)]


def ap(gt_lines, dt_lines, cls="Car", metric="3d", difficulty="moderate") -> float:
    return evaluate_kitti([labels(gt_lines)], [labels(dt_lines)]).ap[metric][cls][difficulty]


def descending(n: int) -> list[float]:
    return [0.9 - 0.01 * k for k in range(n)]


def test_perfect_detections_of_40_boxes_give_39_of_40_sample_points():
    # 40 GT: 40 thresholds fill recall points 0 .. 39/40, recall 1 has none; AP = 39/40 precision-1 points
    gt = cars(40)
    assert ap(gt, scored(gt, descending(40))) == pytest.approx(97.5)
    assert ap(gt, scored(gt, descending(40)), metric="bev", difficulty="easy") == pytest.approx(97.5)


def test_two_boxes_fill_two_sample_points():
    # recall points 0 and 1/40 get a threshold; only the second counts in AP_R40: 100 / 40
    gt = cars(2)
    assert ap(gt, scored(gt, [0.9, 0.8])) == pytest.approx(2.5)


def test_false_positive_above_every_true_positive():
    # precision at the k-th threshold is (k + 1) / (k + 2), maximum to the right 40 / 41 for every point
    gt = cars(40)
    dt = scored(gt, descending(40)) + [line(z=300.0, score=0.95)]
    assert ap(gt, dt) == pytest.approx(39 / 41 * 100)


def test_false_positive_below_every_true_positive_costs_nothing():
    gt = cars(40)
    dt = scored(gt, descending(40)) + [line(z=300.0, score=0.01)]
    assert ap(gt, dt) == pytest.approx(97.5)


def test_iou_threshold_per_class():
    # a length shift d gives 3D and BEV IoU (l - d) / (l + d): 0.6 for d = l / 4
    gt = cars(40)
    assert ap(gt, scored(gt, descending(40), dx=1.0)) == 0.0  # car needs IoU > 0.7
    peds = [line(kind="Pedestrian", z=10.0 + 5.0 * k, hwl=PED_HWL) for k in range(40)]
    dt = [line(kind="Pedestrian", z=10.0 + 5.0 * k, hwl=PED_HWL, dx=0.2, score=s) for k, s in enumerate(descending(40))]
    assert ap(peds, dt, cls="Pedestrian") == pytest.approx(97.5)


def test_height_shift_changes_3d_but_not_bev():
    # camera-y shift 0.3 m of a 1.5 m high car: 3D IoU 1.2 / 1.8 = 0.667 < 0.7, BEV IoU 1
    gt = cars(40)
    dt = scored(gt, descending(40), dy=0.3)
    assert ap(gt, dt, metric="3d") == 0.0
    assert ap(gt, dt, metric="bev") == pytest.approx(97.5)


def test_difficulty_from_height_occlusion_truncation():
    gt = cars(40, height_px=30.0)  # 30 px: moderate and hard, not easy
    dt = scored(gt, descending(40))
    m = evaluate_kitti([labels(gt)], [labels(dt)])
    assert math.isnan(m.ap["3d"]["Car"]["easy"]) and m.num_gt["Car"]["easy"] == 0
    assert m.ap["3d"]["Car"]["moderate"] == pytest.approx(97.5)
    for kw, counted in (({"occ": 1}, (0, 40, 40)), ({"occ": 2}, (0, 0, 40)), ({"trunc": 0.2}, (0, 40, 40)),
                        ({"trunc": 0.4}, (0, 0, 40)), ({"height_px": 40.0}, (0, 40, 40)), ({"height_px": 25.0}, (0, 0, 0))):
        m = evaluate_kitti([labels(cars(40, **kw))], [labels([])])
        assert tuple(m.num_gt["Car"].values()) == counted, kw


def test_ignored_ground_truth_is_neither_hit_nor_miss():
    # a Van under the car detection with the top score: ignored for Car, so no FP
    gt = cars(40) + [line(kind="Van", z=300.0)]
    dt = scored(gt[:40], descending(40)) + [line(z=300.0, score=0.95)]
    assert ap(gt, dt) == pytest.approx(97.5)
    # a Truck is another class: the same detection is a false positive
    gt = cars(40) + [line(kind="Truck", z=300.0)]
    assert ap(gt, dt) == pytest.approx(39 / 41 * 100)
    # Person_sitting is ignored for Pedestrian; DontCare takes no part
    peds = [line(kind="Pedestrian", z=10.0 + 5.0 * k, hwl=PED_HWL) for k in range(40)]
    gt = peds + [line(kind="Person_sitting", z=300.0, hwl=PED_HWL),
                 "DontCare -1 -1 -10 0 0 50 50 -1 -1 -1 -1000 -1000 -1000 -10"]
    dt = scored(peds, descending(40), hwl=PED_HWL) + [line(kind="Pedestrian", z=300.0, hwl=PED_HWL, score=0.95)]
    assert ap(gt, dt, cls="Pedestrian") == pytest.approx(97.5)


def test_small_detections_are_ignored():
    # a 20 px high detection is below the 25 px of moderate: ignored, its GT is then a miss
    gt = cars(40)
    dt = scored(gt[:39], descending(39)) + [line(z=10.0 + 5.0 * 39, height_px=20.0, score=0.1)]
    m = evaluate_kitti([labels(gt)], [labels(dt)])
    # 39 of 40 found: thresholds at recall points 0 .. 38/40, precision 1 there
    assert m.ap["3d"]["Car"]["moderate"] == pytest.approx(38 / 40 * 100)


def test_images_are_matched_separately_and_pooled():
    gt = cars(20)
    dt_a = scored(gt, descending(20))
    dt_b = scored(gt, [s - 0.005 for s in descending(20)])
    m = evaluate_kitti([labels(gt), labels(gt)], [labels(dt_a), labels(dt_b)])
    assert m.num_gt["Car"]["moderate"] == 40
    assert m.ap["3d"]["Car"]["moderate"] == pytest.approx(97.5)
    # the detections of image a do not match the GT of image b
    m = evaluate_kitti([labels(gt), labels([])], [labels([]), labels(dt_a)])
    assert m.ap["3d"]["Car"]["moderate"] == 0.0


def test_table_and_errors():
    gt = cars(40)
    text = kitti_table(evaluate_kitti([labels(gt)], [labels(scored(gt, descending(40)))]))
    assert "| Car | 3D AP_R40 | 0.7 | 97.50 | 97.50 | 97.50 | 40 |" in text
    assert "| Pedestrian | BEV AP_R40 | 0.5 | - | - | - | 0 |" in text
    with pytest.raises(DataError, match="score"):
        evaluate_kitti([labels(gt)], [labels(gt)])
    with pytest.raises(DataError, match="per image"):
        evaluate_kitti([labels(gt)], [])


# --------------------------------------------------------------------------- a KITTI run

KITTI = Path(__file__).resolve().parents[1] / "fixtures" / "real" / "kitti"


@pytest.fixture(scope="module")
def kitti_gbs_run(tmp_path_factory):
    from labelfactory.config import load_config
    from labelfactory.runtime.runner import Runner

    cfg = load_config(None, [f'run.dir="{tmp_path_factory.mktemp("kitti_run")}"', 'dataset.kind="kitti"',
                             f'dataset.root="{KITTI}"'])
    runner = Runner(cfg)
    try:
        runner.run(until="gbs")
    finally:
        runner.close()
    return cfg


def test_run_gt_as_predictions_against_the_label_files(kitti_gbs_run):
    from labelfactory.data.rows import gt_table
    from labelfactory.eval.kitti import eval_kitti_run
    from labelfactory.schemas.codecs import GT_CODEC, LABELS_CODEC
    from labelfactory.store.run import RunStore

    frames_tbl = RunStore(kitti_gbs_run.run.dir).read_table("ingest")
    gt = GT_CODEC.decode(gt_table(frames_tbl))
    pred = LABELS_CODEC.encode(gt.with_fields(scores=np.ones(len(gt)), velocity=np.full((len(gt), 2), np.nan),
                                              parents=gt.ids), sources="student")
    m = eval_kitti_run(kitti_gbs_run, frames_tbl, pred)
    # counted by hand from the two label files (height > 25/40 px, occlusion, truncation)
    assert m.num_gt == {"Car": {"easy": 1, "moderate": 2, "hard": 3},
                        "Pedestrian": {"easy": 8, "moderate": 12, "hard": 15},
                        "Cyclist": {"easy": 2, "moderate": 6, "hard": 6}}
    # every counted box found: N GT fill the recall points 0 .. (N-1)/40, AP_R40 = (N - 1) / 40
    for metric in ("3d", "bev"):
        assert m.ap[metric]["Pedestrian"]["moderate"] == pytest.approx(27.5)
        assert m.ap[metric]["Cyclist"]["moderate"] == pytest.approx(12.5)
        assert m.ap[metric]["Car"]["hard"] == pytest.approx(5.0)
    assert m.ap["3d"]["Car"]["easy"] == 0.0  # one box: its only threshold sits at recall point 0
    assert eval_kitti_run(kitti_gbs_run.model_copy(update={"dataset": _nuscenes_dataset()}), frames_tbl, pred) is None


def _nuscenes_dataset():
    from labelfactory.data.adapters import DatasetConfig

    return DatasetConfig(kind="nuscenes", root="unused")


def test_eval_of_a_kitti_run_prints_the_kitti_table_next_to_the_nuscenes_one(kitti_gbs_run, tmp_path):
    import json

    from labelfactory.eval.run import eval_stage

    _, paths = eval_stage(kitti_gbs_run, "gbs", tmp_path)
    md = paths["markdown"].read_text()
    assert md.index("# nuScenes detection metrics: gbs") < md.index("# KITTI AP_R40 (3D and BEV): gbs")
    assert "| Car | 3D AP_R40 | 0.7 |" in md and "| Cyclist | BEV AP_R40 | 0.5 |" in md
    summary = json.loads(paths["json"].read_text())
    assert set(summary["kitti_ap_r40"]) == {"3d", "bev"}
