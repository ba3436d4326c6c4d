"""Building model inputs from Frames: images + intrinsics, points, targets, collation, errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from labelfactory.classes import CLASS_INDEX
from labelfactory.data.frame import Camera, Frame
from labelfactory.errors import DataError, UnknownClassError
from labelfactory.geometry.projection import project_points
from labelfactory.models.batch import InputSpec, collate, make_local_queries, make_sample, prepare_points, scale_intrinsics
from labelfactory.models.config import StudentConfig, TeacherConfig
from labelfactory.models.grid import BEVGrid
from tests.models.toy import camera_rig, look_at_lidar2cam, toy_frame

TEACHER = TeacherConfig.tiny()


def files_frame(tmp_path, colour_bgr=(0, 0, 255), size=(128, 64), cams=1) -> Frame:
    rig = camera_rig(cams, *size)
    cameras = []
    for cam in rig:
        path = tmp_path / f"{cam.name}.png"
        cv2.imwrite(str(path), np.full((size[1], size[0], 3), colour_bgr, np.uint8))
        cameras.append(Camera(cam.name, str(path), cam.K, cam.lidar2cam, cam.width, cam.height))
    pts = np.array([[1.0, 2.0, -1.0, 255.0, 0], [100.0, 0, 0, 10, 0], [0.0, 0.0, 9.0, 10, 0]], np.float32)
    lidar = tmp_path / "lidar.bin"
    pts.tofile(lidar)
    return Frame("f0", "s0", 0, str(lidar), "nuscenes_bin", tuple(cameras))


def test_scaled_intrinsics_follow_pixel_centres():
    K = np.array([[800.0, 0, 799.5], [0, 800.0, 449.5], [0, 0, 1]])
    T = look_at_lidar2cam(0.3)
    Ks = scale_intrinsics(K, (1600, 900), (224, 128))
    pts = np.array([[10.0, 1.0, 0.5], [20.0, -3.0, -1.0]])
    uv, _ = project_points(pts, K, T)
    uvs, _ = project_points(pts, Ks, T)
    np.testing.assert_allclose(uvs[:, 0] + 0.5, (uv[:, 0] + 0.5) * 224 / 1600)
    np.testing.assert_allclose(uvs[:, 1] + 0.5, (uv[:, 1] + 0.5) * 128 / 900)


def test_sample_from_files(tmp_path):
    frame = files_frame(tmp_path)
    spec = InputSpec.for_teacher(TEACHER.model_copy(update={"lidar": True}))
    s = make_sample(frame, spec, np.array([[0, 0, -1, 4, 2, 1.5, 0]]), ["car"])
    assert s.images.shape == (1, 3, 32, 64) and s.intrinsics.shape == (1, 3, 3) and s.lidar2cam.shape == (1, 4, 4)
    assert s.images[0, 0].mean() > 2 and s.images[0, 2].mean() < -1  # pure red in RGB order, normalised
    np.testing.assert_allclose(s.intrinsics[0], scale_intrinsics(frame.cameras[0].K, (128, 64), (64, 32)))
    assert s.points.tolist() == [[1.0, 2.0, -1.0, 1.0]]  # cropped to the grid, intensity in [0, 1]
    assert s.labels.tolist() == [CLASS_INDEX["car"]] and np.isnan(s.velocity).all()


def test_missing_and_wrong_size_images_name_the_file(tmp_path):
    frame = files_frame(tmp_path)
    spec = InputSpec.for_teacher(TEACHER)
    (tmp_path / "CAM_0.png").unlink()
    with pytest.raises(DataError, match="CAM_0.png"):
        make_sample(frame, spec)
    cv2.imwrite(str(tmp_path / "CAM_0.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(DataError, match="calibration expects 64x128"):
        make_sample(frame, spec)
    with pytest.raises(DataError, match="image"):
        make_sample(frame, spec, images=[np.zeros((5, 5, 3), np.uint8)])


def test_bad_targets_raise():
    frame = toy_frame()
    spec = InputSpec(BEVGrid.tiny())
    with pytest.raises(UnknownClassError):
        make_sample(frame, spec, np.zeros((1, 7)) + [0, 0, 0, 1, 1, 1, 0], ["spaceship"])
    with pytest.raises(DataError, match="frame toy-0"):
        make_sample(frame, spec, np.array([[0, 0, 0, 1, -1, 1, 0]]), ["car"])
    with pytest.raises(DataError, match="class names"):
        make_sample(frame, spec, np.array([[0, 0, 0, 1, 1, 1, 0]]), [])
    with pytest.raises(DataError, match=r"\(N, 7\)"):
        make_sample(frame, spec, np.zeros((2, 5)), ["car", "car"])


def test_points_are_cropped_and_subsampled_reproducibly():
    rng = np.random.default_rng(0)
    raw = np.c_[rng.uniform(-20, 20, (5000, 2)), rng.uniform(-3, 1, 5000), rng.uniform(0, 255, 5000), np.zeros(5000)]
    grid = BEVGrid.tiny()
    a = prepare_points(raw, "nuscenes_bin", grid, 1000, "frame-a")
    b = prepare_points(raw, "nuscenes_bin", grid, 1000, "frame-a")
    c = prepare_points(raw, "nuscenes_bin", grid, 1000, "frame-b")
    assert a.shape == (1000, 4) and np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.all(np.abs(a[:, :2]) < 12.8) and a[:, 3].max() <= 1.0
    kitti = prepare_points(raw[:, :4] / [1, 1, 1, 255], "kitti_bin", grid, 10**6, "k")
    np.testing.assert_allclose(kitti[:, 3].max(), a[:, 3].max(), atol=1e-2)


def test_time_lag_column_follows_the_kept_points():
    rng = np.random.default_rng(1)
    raw = np.c_[rng.uniform(-20, 20, (3000, 2)), rng.uniform(-3, 1, 3000), rng.uniform(0, 255, 3000), np.zeros(3000)]
    lag = np.arange(3000) * 1e-3  # a lag that names its row
    grid = BEVGrid.tiny()
    plain = prepare_points(raw, "nuscenes_bin", grid, 500, "f")
    lagged = prepare_points(raw, "nuscenes_bin", grid, 500, "f", lag=lag)
    assert lagged.shape == (500, 5) and np.array_equal(lagged[:, :4], plain)
    rows = np.rint(lagged[:, 4] / 1e-3).astype(int)
    np.testing.assert_allclose(raw[rows, :3], lagged[:, :3], atol=1e-5)  # each kept point kept its own lag
    with pytest.raises(DataError, match="time lags"):
        prepare_points(raw, "nuscenes_bin", grid, 500, "f", lag=lag[:10])


def test_a_time_lag_student_reads_points_and_lag_from_the_sweep_files(tmp_path):
    from labelfactory.data.sweeps import Sweep

    key = np.array([[1.0, 2.0, -1.0, 255.0, 0], [5.0, 0, -1, 10, 0]], np.float32)
    past = np.array([[3.0, 3.0, -1.0, 100.0, 0]], np.float32)
    key.tofile(tmp_path / "key.bin")
    past.tofile(tmp_path / "past.bin")
    shift = np.eye(4)
    shift[0, 3] = -1.0  # the sweep sensor sat 1 m behind the keyframe's
    frame = Frame("f0", "s0", 1_000_000, str(tmp_path / "key.bin"), "nuscenes_bin", (), nsweeps=2,
                  sweeps=(Sweep(str(tmp_path / "past.bin"), 900_000, shift),))
    cfg = StudentConfig.tiny(time_lag=True)
    s = make_sample(frame, InputSpec.for_student(cfg))
    np.testing.assert_allclose(s.points[:, [0, 1, 4]], [[1.0, 2.0, 0.0], [5.0, 0.0, 0.0], [2.0, 3.0, 0.1]], atol=1e-6)
    assert make_sample(frame, InputSpec.for_student(StudentConfig.tiny())).points.shape == (3, 4)
    with pytest.raises(DataError, match="time lag"):
        make_sample(frame, InputSpec.for_student(cfg), points=key)
    with pytest.raises(ValueError, match="columns"):
        collate([s, make_sample(frame, InputSpec.for_student(StudentConfig.tiny()))])


def test_collate_pads_cameras_and_concatenates_points():
    spec = InputSpec.for_teacher(TEACHER.model_copy(update={"lidar": True}))
    rig = camera_rig(2)
    one = Frame("a", "s", 0, "<memory>", "nuscenes_bin", rig[:1])
    two = Frame("b", "s", 0, "<memory>", "nuscenes_bin", rig)
    img = np.zeros((64, 128, 3), np.uint8)
    pts = np.array([[1, 1, -1, 10, 0], [2, 2, -1, 10, 0]], np.float32)
    s1 = make_sample(one, spec, images=[img], points=pts[:1])
    s2 = make_sample(two, spec, images=[img, img], points=pts)
    b = collate([s1, s2])
    assert b.images.shape == (2, 2, 3, 32, 64) and b.image_size == (64, 32)
    assert b.camera_valid.tolist() == [[True, False], [True, True]]
    assert b.point_batch.tolist() == [0, 1, 1] and len(b) == 2 and b.frame_ids == ["a", "b"]
    with pytest.raises(ValueError):
        collate([s1, make_sample(one, InputSpec.for_student(StudentConfig.tiny()), points=pts)])


def test_local_queries_mark_unmatched_rows():
    boxes = np.array([[0, 0, 0, 4, 2, 1.5, 0], [5, 5, 0, 1, 1, 1, 0]], float)
    targets = np.array([[0.5, 0, 0, 4.2, 2, 1.5, 0.1], [np.nan] * 7])
    q = make_local_queries(boxes, ["truck", "bus"], targets, ["car", None])
    assert q.matched.tolist() == [True, False] and q.target_labels.tolist() == [CLASS_INDEX["car"], -1]
    assert q.labels.tolist() == [CLASS_INDEX["truck"], CLASS_INDEX["bus"]]
    inference = make_local_queries(boxes, ["truck", "bus"])
    assert not inference.matched.any() and len(inference) == 2
    with pytest.raises(DataError):
        make_local_queries(boxes, ["truck", "bus"], targets, [None, None])
