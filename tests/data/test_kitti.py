"""KITTI adapter on two real KITTI object frames (tests/fixtures/real/kitti, see NOTICE.md)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.data.data_fixture_paths import KITTI
from labelfactory.classes import CLASSES
from labelfactory.data.adapters import DatasetConfig, make_adapter
from labelfactory.data.kitti import KittiAdapter, read_calib, read_labels
from labelfactory.errors import ConfigError, DataError, UnknownClassError
from labelfactory.geometry.boxes import normalize_yaw
from labelfactory.geometry.projection import box_to_image_rect, in_image, project_points

TRAINING = KITTI / "training"


@pytest.fixture(scope="module")
def adapter() -> KittiAdapter:
    return make_adapter(DatasetConfig(kind="kitti", root=str(KITTI)))


@pytest.fixture(scope="module")
def frames(adapter):
    return [adapter.load(f) for f in adapter.list_frames()]


def _raw_calib(frame_id: str) -> dict[str, np.ndarray]:
    out = {}
    for line in (TRAINING / "calib" / f"{frame_id}.txt").read_text().splitlines():
        if ":" not in line:
            continue
        key, vals = line.split(":", 1)
        out[key] = np.array(vals.split(), dtype=np.float64)
    return out


def _gt_labels(frame_id: str):
    labels = read_labels(TRAINING / "label_2" / f"{frame_id}.txt")
    return [lb for lb in labels if lb.type not in ("DontCare", "Misc", "Tram")]


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    iw = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    area = lambda r: (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])  # noqa: E731
    return iw * ih / (area(a) + area(b) - iw * ih)


def test_frames_cameras_and_classes(adapter, frames):
    assert adapter.list_frames() == ["000076", "000134"]
    assert KittiAdapter(TRAINING).list_frames() == adapter.list_frames()  # root may be the split folder
    sizes = {f.frame_id: (f.cameras[0].width, f.cameras[0].height) for f in frames}
    assert sizes == {"000076": (1238, 374), "000134": (1224, 370)}  # PNG headers (see `file`)
    for f in frames:
        assert [c.name for c in f.cameras] == ["CAM2"] and f.lidar_format == "kitti_bin"
        assert len(f.gt) == len(_gt_labels(f.frame_id)) and set(f.gt.classes) <= set(CLASSES)
        assert f.points().shape[1] == 4


def test_camera_reproduces_p2_projection(frames):
    """K @ lidar2cam must equal P2 @ R0_rect @ Tr_velo_to_cam (P2's offset folded into the extrinsic)."""
    for f in frames:
        raw = _raw_calib(f.frame_id)
        rect, velo = np.eye(4), np.eye(4)
        rect[:3, :3] = raw["R0_rect"].reshape(3, 3)
        velo[:3] = raw["Tr_velo_to_cam"].reshape(3, 4)
        expected = raw["P2"].reshape(3, 4) @ rect @ velo
        cam = f.cameras[0]
        np.testing.assert_allclose(cam.K @ cam.lidar2cam[:3], expected, rtol=1e-9, atol=1e-9)
        assert np.allclose(cam.lidar2cam[3], [0, 0, 0, 1])


def test_boxes_agree_with_openpcdet_conversion(frames):
    """Independent reference: OpenPCDet's get_infos (rect_to_lidar(loc), z += h/2, yaw = -(pi/2 + ry))."""
    for f in frames:
        calib = read_calib(TRAINING / "calib" / f"{f.frame_id}.txt")
        labels = _gt_labels(f.frame_id)
        loc = np.array([lb.location for lb in labels])
        loc_lidar = np.c_[loc, np.ones(len(loc))] @ calib.rect2lidar[:3].T
        h = np.array([lb.hwl[0] for lb in labels])
        loc_lidar[:, 2] += h / 2
        yaw = -(np.pi / 2 + np.array([lb.rotation_y for lb in labels]))
        np.testing.assert_allclose(f.gt.boxes[:, :3], loc_lidar, atol=0.03)  # axes misaligned by ~0.01 rad
        assert np.abs(normalize_yaw(f.gt.boxes[:, 6] - yaw)).max() < 0.02
        np.testing.assert_allclose(f.gt.boxes[:, 3:6], [[lb.hwl[2], lb.hwl[1], lb.hwl[0]] for lb in labels])


def test_every_label_box_contains_lidar_points(frames):
    counts = np.concatenate([f.gt.num_points for f in frames])
    assert counts.size == 24
    assert np.all(counts > 0)
    assert np.mean(counts >= 10) >= 0.9


def test_box_centres_project_inside_the_image(frames):
    for f in frames:
        cam = f.cameras[0]
        uv, depth = project_points(f.gt.boxes[:, :3], cam.K, cam.lidar2cam)
        assert np.all(in_image(uv, depth, cam.width, cam.height))


def test_2d_labels_enclose_projected_3d_boxes(adapter, frames):
    ious, visible = [], []
    for f in frames:
        cam = f.cameras[0]
        rects, valid = box_to_image_rect(f.gt.boxes, cam.K, cam.lidar2cam, cam.width, cam.height)
        ann = adapter.annotations_2d(f.frame_id)
        assert valid.all() and len(ann) == len(f.gt)
        assert [a["class_name"] for a in ann] == list(f.gt.classes)
        labelled = np.array([[a["x1"], a["y1"], a["x2"], a["y2"]] for a in ann])
        ious.append(_iou(rects, labelled))
        visible.append([lb.truncated == 0 and lb.occluded == 0 for lb in _gt_labels(f.frame_id)])
    ious, visible = np.concatenate(ious), np.concatenate(visible)
    # occluded objects' 2D boxes cover only their visible part, so the bar is for fully visible ones
    assert visible.sum() >= 10 and np.all(ious[visible] > 0.5)
    assert np.median(ious) > 0.7


def test_annotations_2d_skip_dontcare(adapter):
    ann = adapter.annotations_2d("000134")
    n_dontcare = sum(lb.type == "DontCare" for lb in read_labels(TRAINING / "label_2" / "000134.txt"))
    assert n_dontcare == 2 and len(ann) == 15
    assert {a["camera"] for a in ann} == {"CAM2"}


def test_fingerprint_tracks_label_content(kitti_copy):
    a = KittiAdapter(kitti_copy)
    before = a.fingerprint("000076")
    assert before == KittiAdapter(kitti_copy).fingerprint("000076") and len(before) == 64
    assert before != a.fingerprint("000134")
    label = kitti_copy / "training" / "label_2" / "000076.txt"
    label.write_text(label.read_text().replace("Pedestrian", "Cyclist", 1))
    assert a.fingerprint("000076") != before


def test_max_frames_and_cameras():
    assert KittiAdapter(KITTI, max_frames=1).list_frames() == ["000076"]
    with pytest.raises(ConfigError, match="CAM_FRONT"):
        KittiAdapter(KITTI, cameras=["CAM_FRONT"])


# ------------------------------------------------------------------ bad input
def test_truncated_velodyne(kitti_copy):
    path = kitti_copy / "training" / "velodyne" / "000134.bin"
    path.write_bytes(path.read_bytes()[:-6])
    with pytest.raises(DataError, match="000134.bin") as err:
        KittiAdapter(kitti_copy).load("000134")
    assert "truncated" in str(err.value) and "fix:" in str(err.value)


def test_missing_image(kitti_copy):
    (kitti_copy / "training" / "image_2" / "000076.png").unlink()
    with pytest.raises(DataError, match="000076.png"):
        KittiAdapter(kitti_copy).load("000076")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.replace("P2:", "P9:"), "no P2"),
        (lambda t: t.replace("-3.321029000000e-01", ""), "Tr_velo_to_cam must hold 12"),
        (lambda t: t.replace("R0_rect: 9.999128000000e-01", "R0_rect: nan"), "R0_rect must hold 9 finite"),
    ],
)
def test_bad_calibration(kitti_copy, edit, message):
    path = kitti_copy / "training" / "calib" / "000134.txt"
    path.write_text(edit(path.read_text()))
    with pytest.raises(DataError, match=message) as err:
        KittiAdapter(kitti_copy).load("000134")
    assert "000134.txt" in str(err.value)


def test_unknown_class(kitti_copy):
    path = kitti_copy / "training" / "label_2" / "000076.txt"
    path.write_text(path.read_text().replace("Cyclist", "Hovercraft"))
    with pytest.raises(UnknownClassError, match="Hovercraft") as err:
        KittiAdapter(kitti_copy).load("000076")
    assert "000076.txt:4" in str(err.value)


def test_non_positive_dimensions(kitti_copy):
    path = kitti_copy / "training" / "label_2" / "000076.txt"
    lines = path.read_text().splitlines()
    fields = lines[1].split()
    fields[8] = "0.00"  # height
    lines[1] = " ".join(fields)
    path.write_text("\n".join(lines))
    with pytest.raises(DataError, match=r"lines \[2\]"):
        KittiAdapter(kitti_copy).load("000076")


def test_malformed_label_line(kitti_copy):
    path = kitti_copy / "training" / "label_2" / "000134.txt"
    path.write_text(path.read_text() + "Car 0.00 0\n")
    with pytest.raises(DataError, match="line 18"):
        KittiAdapter(kitti_copy).load("000134")


def test_empty_and_missing_dataset(tmp_path):
    with pytest.raises(DataError, match="no velodyne"):
        KittiAdapter(tmp_path)
    (tmp_path / "velodyne").mkdir()
    with pytest.raises(DataError, match="no frames"):
        KittiAdapter(tmp_path)
