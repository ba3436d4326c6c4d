"""nuScenes submission JSON and KITTI label export, each round-tripped through its importer."""

from __future__ import annotations

import json

import numpy as np
import pytest

from labelfactory.classes import CLASSES
from labelfactory.data.frame import Camera
from labelfactory.data.kitti import read_calib, read_labels, labels_to_boxes
from labelfactory.errors import DataError
from labelfactory.eval import (
    FrameDetections,
    boxes_to_kitti,
    kitti_to_boxes,
    parse_kitti_labels,
    read_kitti_labels,
    read_nuscenes_submission,
    submission_to_frame,
    write_kitti_labels,
    write_nuscenes_submission,
)
from labelfactory.eval.export import default_attributes, lidar_to_global, nuscenes_submission
from labelfactory.eval.kitti_labels import kitti_label_lines
from labelfactory.geometry.boxes import normalize_yaw
from tests.data.data_fixture_paths import KITTI, NUSCENES_DEMO


def rigid(yaw: float, roll: float = 0.0, pitch: float = 0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    def rot(axis, a):
        c, s = np.cos(a), np.sin(a)
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        m = np.eye(3)
        m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
        return m

    m = np.eye(4)
    m[:3, :3] = rot(2, yaw) @ rot(1, pitch) @ rot(0, roll)
    m[:3, 3] = t
    return m


def random_frame(rng, token: str, n: int, tilt: float = 0.02) -> FrameDetections:
    boxes = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(-2, 1, n), rng.uniform(0.3, 6, (n, 3)),
                  rng.uniform(-np.pi, np.pi, n)]
    return FrameDetections(
        token, boxes, rng.choice(CLASSES, n), rng.random(n),
        lidar2ego=rigid(-np.pi / 2 + 0.01, tilt, -tilt, (0.94, 0.0, 1.84)),
        ego2global=rigid(rng.uniform(-np.pi, np.pi), tilt / 2, tilt, (411.3, 1180.9, 0.2)),
        velocity=rng.normal(0, 4, (n, 2)),
    )


# ------------------------------------------------------------------ nuScenes submission
def test_nuscenes_submission_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    frames = [random_frame(rng, f"token{i}", n) for i, n in enumerate((40, 0, 17))]
    path = write_nuscenes_submission(tmp_path / "results_nusc.json", frames)
    payload = json.loads(path.read_text())
    assert list(payload["results"]) == ["token0", "token1", "token2"] and payload["results"]["token1"] == []
    assert payload["meta"]["use_lidar"] is True
    box = payload["results"]["token0"][0]
    assert set(box) == {"sample_token", "translation", "size", "rotation", "velocity", "detection_name",
                        "detection_score", "attribute_name"}
    assert type(box["detection_score"]) is float and len(box["velocity"]) == 2
    for f in frames:
        back = submission_to_frame(payload["results"][f.sample_token], f.sample_token, f.lidar2ego, f.ego2global)
        np.testing.assert_allclose(back.boxes[:, :6], f.boxes[:, :6], atol=1e-6)
        np.testing.assert_allclose(normalize_yaw(back.boxes[:, 6] - f.boxes[:, 6]), 0.0, atol=1e-6)
        np.testing.assert_allclose(back.velocity, f.velocity, atol=1e-6)
        np.testing.assert_array_equal(back.names, f.names)
        np.testing.assert_array_equal(back.scores, f.scores)
    # read as global EvalBoxes: sizes (w, l, h), centres transformed, rows in results order
    eb = read_nuscenes_submission(path)
    f0 = frames[0]
    t, size, _, vel = lidar_to_global(f0.boxes, f0.velocity, f0.lidar2ego, f0.ego2global)
    np.testing.assert_allclose(eb.translation[:40], t, atol=1e-9)
    np.testing.assert_array_equal(eb.size[:40], f0.boxes[:, [4, 3, 5]])
    np.testing.assert_allclose(eb.velocity[:40], vel, atol=1e-9)
    assert eb.sample.tolist() == ["token0"] * 40 + ["token2"] * 17


def test_global_yaw_of_flat_poses_adds_up():
    rng = np.random.default_rng(1)
    f = random_frame(rng, "t", 10, tilt=0.0)
    eb_yaw = read_yaw(f)
    expected = f.boxes[:, 6] + np.arctan2(f.lidar2ego[1, 0], f.lidar2ego[0, 0]) + np.arctan2(f.ego2global[1, 0], f.ego2global[0, 0])
    np.testing.assert_allclose(normalize_yaw(eb_yaw - expected), 0.0, atol=1e-9)


def read_yaw(f: FrameDetections) -> np.ndarray:
    from labelfactory.geometry.rotations import quaternion_yaw

    payload = nuscenes_submission([f])
    return quaternion_yaw(np.array([b["rotation"] for b in payload["results"][f.sample_token]]))


def test_real_nuscenes_poses_round_trip():
    from labelfactory.data.nuscenes_info import NuScenesInfoAdapter

    adapter = NuScenesInfoAdapter(NUSCENES_DEMO)
    frame = adapter.load(adapter.list_frames()[0])
    gt = frame.gt
    ok = np.all(np.isfinite(gt.velocity), axis=1)
    f = FrameDetections(frame.frame_id, gt.boxes[ok], gt.classes[ok], np.ones(ok.sum()), frame.lidar2ego,
                        frame.ego2global, gt.velocity[ok])
    back = submission_to_frame(nuscenes_submission([f])["results"][frame.frame_id], frame.frame_id,
                               frame.lidar2ego, frame.ego2global)
    np.testing.assert_allclose(back.boxes[:, :6], f.boxes[:, :6], atol=1e-6)
    np.testing.assert_allclose(normalize_yaw(back.boxes[:, 6] - f.boxes[:, 6]), 0.0, atol=1e-6)
    np.testing.assert_allclose(back.velocity, f.velocity, atol=1e-6)


def test_attribute_heuristic_is_openpcdets():
    names = ["car", "car", "bus", "bus", "pedestrian", "pedestrian", "bicycle", "bicycle", "barrier", "truck"]
    v = np.array([[0.3, 0], [0.1, 0.1], [0, 0.5], [0, 0], [1, 1], [0, 0], [0.2, 0.1], [0, 0], [3, 3], [0, 0]])
    assert default_attributes(names, v).tolist() == [
        "vehicle.moving", "vehicle.parked", "vehicle.moving", "vehicle.stopped", "pedestrian.moving",
        "pedestrian.standing", "cycle.with_rider", "cycle.without_rider", "cycle.with_rider", "vehicle.parked",
    ]


def test_unknown_speed_gets_the_class_fallback_not_the_stationary_attribute():
    """NaN speed is not "standing still": a pedestrian / bus of unknown speed gets its class's most
    frequent attribute (pedestrian.moving, vehicle.moving), not standing / stopped."""
    names = ["pedestrian", "bus", "car", "bicycle", "pedestrian", "bus"]
    v = np.array([[np.nan, np.nan]] * 4 + [[0.0, 0.0]] * 2)
    assert default_attributes(names, v).tolist() == [
        "pedestrian.moving", "vehicle.moving", "vehicle.parked", "cycle.without_rider", "pedestrian.standing",
        "vehicle.stopped",
    ]


def test_unknown_velocity_is_written_nan_never_zero(tmp_path):
    """Rows of unknown velocity (NaN, or velocity=None) are written as [NaN, NaN] (Python's json,
    the devkit's reader, takes them back as NaN) with the class's fallback attribute; known rows
    keep their velocity."""
    rng = np.random.default_rng(3)
    f = random_frame(rng, "t", 4)
    vel = f.velocity.copy()
    vel[[1, 3]] = np.nan
    names = ["pedestrian", "pedestrian", "car", "bus"]
    frames = [FrameDetections("t", f.boxes, names, f.scores, f.lidar2ego, f.ego2global, vel),
              FrameDetections("none", f.boxes, names, f.scores, f.lidar2ego, f.ego2global)]
    payload = json.loads(write_nuscenes_submission(tmp_path / "r.json", frames).read_text())
    got = np.array([b["velocity"] for b in payload["results"]["t"]], dtype=np.float64)
    assert np.isnan(got[[1, 3]]).all() and np.isfinite(got[[0, 2]]).all()
    _, _, _, expected = lidar_to_global(f.boxes, vel, f.lidar2ego, f.ego2global)
    np.testing.assert_allclose(got[[0, 2]], expected[[0, 2]], atol=1e-12)
    assert payload["results"]["t"][3]["attribute_name"] == "vehicle.moving"
    none = payload["results"]["none"]
    assert all(np.isnan(b["velocity"]).all() for b in none)
    assert [b["attribute_name"] for b in none] == ["pedestrian.moving", "pedestrian.moving", "vehicle.parked",
                                                   "vehicle.moving"]
    assert np.isnan(read_nuscenes_submission(tmp_path / "r.json").velocity[[1, 3, 4, 5, 6, 7]]).all()


def test_submission_refuses_what_the_devkit_refuses():
    rng = np.random.default_rng(2)
    big = random_frame(rng, "big", 501)
    with pytest.raises(DataError, match="at most 500"):
        nuscenes_submission([big])
    kept = nuscenes_submission([big], keep_top=True)["results"]["big"]
    assert len(kept) == 500 and min(b["detection_score"] for b in kept) >= np.sort(big.scores)[1]
    f = random_frame(rng, "dup", 3)
    with pytest.raises(DataError, match="given twice"):
        nuscenes_submission([f, f])
    with pytest.raises(DataError, match="finite"):
        FrameDetections("nan", f.boxes, f.names, np.full(3, np.nan), f.lidar2ego, f.ego2global)
    half = np.zeros((3, 2))
    half[0, 0] = np.nan
    with pytest.raises(DataError, match="NaN in both components"):
        FrameDetections("half", f.boxes, f.names, f.scores, f.lidar2ego, f.ego2global, half)
    with pytest.raises(DataError, match="NaN in both components"):
        FrameDetections("inf", f.boxes, f.names, f.scores, f.lidar2ego, f.ego2global, np.full((3, 2), np.inf))
    with pytest.raises(DataError, match="rigid"):
        FrameDetections("skew", f.boxes, f.names, f.scores, np.diag([2.0, 1, 1, 1]), f.ego2global)


def test_reading_a_broken_submission_names_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"meta": {}, "results": {"a": [{"sample_token": "b"}]}}))
    with pytest.raises(DataError, match="bad.json"):
        read_nuscenes_submission(bad)


# ------------------------------------------------------------------ KITTI labels
def kitti_camera(frame_id: str = "000076") -> tuple[Camera, np.ndarray]:
    calib = read_calib(KITTI / "training" / "calib" / f"{frame_id}.txt")
    return Camera("CAM2", "image.png", calib.K, calib.lidar2cam, 1242, 375), np.linalg.inv(calib.rect2lidar)


def test_kitti_round_trip_on_real_calibration(tmp_path):
    camera, lidar2rect = kitti_camera()
    rng = np.random.default_rng(3)
    n = 30
    boxes = np.c_[rng.uniform(5, 40, n), rng.uniform(-10, 10, n), rng.uniform(-1.5, -0.5, n),
                  rng.uniform(0.5, 5, (n, 3)), rng.uniform(-np.pi, np.pi, n)]
    names = rng.choice(CLASSES, n)
    scores = rng.random(n)
    path = tmp_path / "000076.txt"
    written = write_kitti_labels(path, boxes, names, camera, lidar2rect, scores, decimals=9)
    assert written.all()  # all in front of the camera
    read = read_kitti_labels(path, lidar2rect)
    back, back_names, back_scores = read.boxes, read.classes, read.scores
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-6)
    np.testing.assert_allclose(normalize_yaw(back[:, 6] - boxes[:, 6]), 0.0, atol=1e-6)
    np.testing.assert_array_equal(back_names, names)
    np.testing.assert_allclose(back_scores, scores, atol=1e-9)
    # the adapter's own reader gives the same boxes
    np.testing.assert_allclose(labels_to_boxes(read_labels(path), read_calib(KITTI / "training/calib/000076.txt")),
                               back, atol=1e-9)


def test_kitti_export_reproduces_real_label_file():
    """Export the adapter's boxes of a real label_2 file and compare with the file's fields."""
    camera, lidar2rect = kitti_camera()
    label_path = KITTI / "training" / "label_2" / "000076.txt"
    original = parse_kitti_labels(label_path.read_text(), str(label_path))
    objects = original.name != ""
    boxes = kitti_to_boxes(original, lidar2rect)[objects]
    labels, visible = boxes_to_kitti(boxes, original.name[objects], camera, lidar2rect)
    assert visible.all()
    np.testing.assert_allclose(labels.location, original.location[objects], atol=1e-9)
    np.testing.assert_allclose(labels.hwl, original.hwl[objects], atol=1e-12)
    np.testing.assert_allclose(normalize_yaw(labels.rotation_y - original.rotation_y[objects]), 0, atol=1e-9)
    # alpha: 2-decimal rounding of alpha and ry plus KITTI's own alpha convention (camera 2, not the rect origin)
    np.testing.assert_allclose(normalize_yaw(labels.alpha - original.alpha[objects]), 0, atol=0.02)
    # projected 3D boxes enclose roughly the annotated 2D boxes (annotators draw the visible extent)
    assert np.median(np.abs(labels.bbox - original.bbox[objects])) < 15.0
    kitti_types = set(original.kitti_type[objects].tolist()) & {"Car", "Pedestrian", "Cyclist", "Truck"}
    assert kitti_types <= set(labels.kitti_type.tolist())


def test_kitti_visibility_types_and_default_precision(tmp_path):
    camera, lidar2rect = kitti_camera()
    boxes = np.array([[20.0, 1.0, -1.0, 4.0, 1.8, 1.5, 0.3],   # in view
                      [-20.0, 0.0, -1.0, 4.0, 1.8, 1.5, 0.0]])  # behind the camera
    keep = write_kitti_labels(tmp_path / "a.txt", boxes, ["bus", "bicycle"], camera, lidar2rect)
    assert keep.tolist() == [True, False]
    lines = (tmp_path / "a.txt").read_text().splitlines()
    assert len(lines) == 1 and lines[0].split()[0] == "bus" and len(lines[0].split()) == 15
    read = read_kitti_labels(tmp_path / "a.txt", lidar2rect)
    back, names, scores = read.boxes, read.classes, read.scores
    assert names.tolist() == ["bus"] and np.isnan(scores).all()
    np.testing.assert_allclose(back[0, :6], boxes[0, :6], atol=2e-4)  # 4 decimals
    labels, _ = boxes_to_kitti(boxes, ["bicycle", "car"], camera, lidar2rect)
    assert labels.kitti_type.tolist() == ["Cyclist", "Car"]
    assert kitti_label_lines(labels, decimals=2)[0].startswith("Cyclist 0.00 0 ")


def test_kitti_parse_errors_name_the_file():
    with pytest.raises(DataError, match="my_label.txt"):
        parse_kitti_labels("Car 0 0 1 2 3\n", where="my_label.txt")
    from labelfactory.errors import UnknownClassError

    with pytest.raises(UnknownClassError, match="Spaceship"):
        parse_kitti_labels("Spaceship " + " ".join(["0"] * 14), where="x.txt")
