"""Simulated backend: exact projection when noise-free, a noise model that behaves as documented."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from shapely.geometry import box as shapely_box
from shapely.ops import unary_union

from labelfactory.detectors.base import stable_hash64
from labelfactory.detectors.simulated import CONFUSABLE, SimulatedConfig, occlusion_fraction
from labelfactory.geometry.projection import box_to_image_rect
from labelfactory.stages.detect2d import Detect2DConfig, detector_metadata
from tests.detect2d.helpers import assert_valid_detections, boxes_of, camera, detect, frame, rect_iou, run_config

CARS = np.array([
    [12.0, 0.0, 0.0, 4.5, 1.8, 1.5, 0.2],    # front camera
    [25.0, -6.0, 0.2, 7.0, 2.5, 3.0, -0.1],   # front
    [8.0, 8.0, 0.0, 4.5, 1.8, 1.5, 1.2],     # between front and left: seen by both
    [1.0, 15.0, 0.0, 0.6, 0.6, 1.75, 0.0],   # left camera
    [-20.0, 0.0, 0.0, 4.5, 1.8, 1.5, 0.0],   # behind every camera
])
CLASSES = ["car", "truck", "bus", "pedestrian", "car"]


def two_camera_frame(frame_id="f0"):
    cams = (camera("CAM_FRONT", 0.0), camera("CAM_LEFT", np.pi / 2))
    return frame(CARS, CLASSES, cams, frame_id)


def noise_free(**kw) -> Detect2DConfig:
    return Detect2DConfig(backend="simulated", simulated=SimulatedConfig.noise_free(), min_score=0.0, nms_iou=1.0, **kw)


def test_noise_free_reproduces_projected_rects_exactly():
    fr = two_camera_frame()
    table = detect(fr, noise_free())
    assert_valid_detections(table, fr)
    got = boxes_of(table)
    expected = []
    for cam in fr.cameras:
        rects, valid = box_to_image_rect(CARS, cam.K, cam.lidar2cam, cam.width, cam.height)
        expected += [(cam.name, CLASSES[i], tuple(rects[i])) for i in np.flatnonzero(valid)]
    actual = [(c, k, tuple(b)) for c, k, b in zip(table.column("camera").to_pylist(),
                                                  table.column("class_name").to_pylist(), got)]
    assert len(actual) == len(expected) == 5  # boxes 0, 1, 2 in front, 2 and 3 left, 4 in none
    for (ec, ek, eb), (ac, ak, ab) in zip(sorted(expected), sorted(actual)):
        assert (ec, ek) == (ac, ak)
        np.testing.assert_allclose(ab, eb, atol=1e-3)  # float32 column
    assert table.column("detector").to_pylist() == ["simulated"] * 5


def test_deterministic_per_frame_and_independent_of_other_frames():
    cfg = Detect2DConfig(backend="simulated", min_score=0.0)
    a = detect(two_camera_frame("f0"), cfg)
    b = detect(two_camera_frame("f0"), cfg)
    assert a.equals(b)
    c = detect(two_camera_frame("f1"), cfg)
    assert not boxes_of(c).shape == boxes_of(a).shape or not np.allclose(boxes_of(c), boxes_of(a))
    # the frame seed is a fixed function of the id: the first 8 bytes of its sha256, little endian
    # (Python's hash() would change with PYTHONHASHSEED)
    assert stable_hash64("f0") == int.from_bytes(hashlib.sha256(b"f0").digest()[:8], "little")


def test_seed_changes_output():
    fr = two_camera_frame()
    a = detect(fr, Detect2DConfig(simulated=SimulatedConfig(seed=1), min_score=0.0))
    b = detect(fr, Detect2DConfig(simulated=SimulatedConfig(seed=2), min_score=0.0))
    assert a.num_rows != b.num_rows or not np.allclose(boxes_of(a), boxes_of(b))


def test_only_prompted_classes_are_detected():
    fr = two_camera_frame()
    config = run_config("custom", seen=["car"], unseen=["truck"])
    table = detect(fr, noise_free(), config)
    assert set(table.column("class_name").to_pylist()) == {"car", "truck"}


def test_class_confusion_uses_confusable_classes():
    fr = two_camera_frame()
    sim = SimulatedConfig.noise_free().model_copy(update={"confusion_rate": 1.0})
    table = detect(fr, Detect2DConfig(simulated=sim, min_score=0.0, nms_iou=1.0))
    assert table.num_rows == 5
    for cam_name, box, cls in zip(table.column("camera").to_pylist(), boxes_of(table),
                                  table.column("class_name").to_pylist()):
        cam = fr.camera(cam_name)
        rects, valid = box_to_image_rect(CARS, cam.K, cam.lidar2cam, cam.width, cam.height)
        (i,) = np.flatnonzero(valid & np.all(np.abs(rects - box) < 1e-3, axis=1))
        assert cls in CONFUSABLE[CLASSES[i]]


def test_false_positives_score_lower_than_true_positives():
    sim = SimulatedConfig(miss_base=0.0, occlusion_weight=0.0, distance_weight=0.0, small_weight=0.0, jitter=0.0,
                          confusion_rate=0.0, fp_per_image=4.0)
    cfg = Detect2DConfig(simulated=sim, min_score=0.0, nms_iou=1.0)
    tp_scores, fp_scores = [], []
    for k in range(40):
        fr = two_camera_frame(f"fp{k}")
        table = detect(fr, cfg)
        assert_valid_detections(table, fr)
        rects = {c.name: box_to_image_rect(CARS, c.K, c.lidar2cam, c.width, c.height) for c in fr.cameras}
        for cam, b, s in zip(table.column("camera").to_pylist(), boxes_of(table), table.column("score").to_pylist()):
            r, v = rects[cam]
            exact = np.any(np.all(np.abs(r[v] - b) < 1e-3, axis=1))
            (tp_scores if exact else fp_scores).append(s)
    assert len(tp_scores) == 40 * 5
    assert 40 * 2 * 4 * 0.6 < len(fp_scores) < 40 * 2 * 4 * 1.4  # Poisson(4) per camera image
    assert np.mean(fp_scores) + 0.3 < np.mean(tp_scores)


def test_occlusion_fraction_matches_exact_union():
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = 8
        xy = rng.uniform(0, 200, (n, 2))
        rects = np.concatenate([xy, xy + rng.uniform(10, 80, (n, 2))], axis=1)
        depth = rng.uniform(5, 50, n)
        got = occlusion_fraction(rects, depth)
        for i in range(n):
            nearer = [shapely_box(*rects[j]) for j in range(n) if depth[j] < depth[i]]
            target = shapely_box(*rects[i])
            exact = target.intersection(unary_union(nearer)).area / target.area if nearer else 0.0
            assert abs(got[i] - exact) <= 0.13


def _street(rng: np.random.Generator, n: int) -> tuple[np.ndarray, list[str]]:
    """``n`` cars ahead of the ego vehicle, 5-80 m, in a 20 m wide street (many overlap in the image)."""
    x = rng.uniform(5.0, 80.0, n)
    y = rng.uniform(-10.0, 10.0, n)
    boxes = np.stack([x, y, np.zeros(n), np.full(n, 4.5), np.full(n, 1.8), np.full(n, 1.5),
                      rng.uniform(-0.3, 0.3, n)], axis=1)
    return boxes, ["car"] * n


def test_default_noise_misses_far_occluded_and_small_objects():
    """Statistics over 150 fixed-seed frames: recall < 1, and the misses concentrate where the
    model says (far, occluded, small), measured independently of the simulator's own estimate."""
    rng = np.random.default_rng(123)
    cfg = Detect2DConfig(backend="simulated", min_score=0.0, nms_iou=1.0,
                         simulated=SimulatedConfig(seed=5, fp_per_image=0.0, confusion_rate=0.0))
    cam = camera("CAM_FRONT", 0.0)
    rows = []  # (detected, distance, occlusion, size_px)
    for k in range(150):
        boxes, classes = _street(rng, 12)
        fr = frame(boxes, classes, (cam,), f"street{k}")
        table = detect(fr, cfg)
        rects, valid = box_to_image_rect(boxes, cam.K, cam.lidar2cam, cam.width, cam.height)
        dets = boxes_of(table)
        depth = boxes[:, 0]
        for i in np.flatnonzero(valid):
            target = shapely_box(*rects[i])
            nearer = [shapely_box(*rects[j]) for j in np.flatnonzero(valid) if depth[j] < depth[i]]
            occ = target.intersection(unary_union(nearer)).area / target.area if nearer else 0.0
            hit = bool(len(dets)) and rect_iou(rects[i:i + 1], dets).max() >= 0.5
            rows.append((hit, float(np.hypot(*boxes[i, :2])), occ, float(np.sqrt(target.area))))
    hit, dist, occ, size = (np.array(c) for c in zip(*rows))
    miss = ~hit
    assert 0.2 < hit.mean() < 0.95
    clear = occ < 0.05
    assert miss[(dist < 25) & clear].mean() < 0.5 * miss[(dist > 55) & clear].mean()
    assert miss[(occ < 0.05) & (dist < 40)].mean() < 0.5 * miss[(occ > 0.6) & (dist < 40)].mean()
    assert miss[(size > 64) & clear].mean() < 0.5 * miss[(size < 24) & clear].mean()


def test_metadata_tags_simulated():
    meta = detector_metadata(Detect2DConfig(backend="simulated"))
    assert meta["simulated"] == "true" and meta["detector"] == "simulated"
    assert "SIMULATED" in meta["detector_note"]
    assert '"jitter": 0.05' in meta["simulated_noise"]


def test_simulated_config_rejects_unknown_knobs():
    with pytest.raises(Exception, match="extra"):
        SimulatedConfig(jiter=0.1)
