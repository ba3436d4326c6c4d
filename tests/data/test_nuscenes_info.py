"""nuscenes-info adapter on the real mmdetection3d demo frame (tests/fixtures/real, see NOTICE.md)."""

from __future__ import annotations

import logging
import os
import pickle
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from tests.data.data_fixture_paths import NUSCENES_DEMO
from labelfactory.classes import CLASSES
from labelfactory.data.adapters import Adapter, DatasetConfig, make_adapter
from labelfactory.data.nuscenes import NUSCENES_CAMERAS
from labelfactory.data.nuscenes_info import NuScenesInfoAdapter
from labelfactory.errors import ConfigError, DataError, UnknownClassError
from labelfactory.geometry.boxes import count_points_in_boxes
from labelfactory.geometry.projection import in_image, project_points

TOKEN = "ca9a282c9e77460f8360f564131a8af5"


@pytest.fixture(scope="module")
def adapter() -> NuScenesInfoAdapter:
    return make_adapter(DatasetConfig(kind="nuscenes-info", root=str(NUSCENES_DEMO)))


@pytest.fixture(scope="module")
def frame(adapter):
    return adapter.load(TOKEN)


@pytest.fixture(scope="module")
def raw_entry() -> dict:
    return pickle.loads(next(NUSCENES_DEMO.glob("*.pkl")).read_bytes())["data_list"][0]


def _rewrite_info(folder: Path, edit) -> None:
    pkl = next(folder.glob("*.pkl"))
    info = pickle.loads(pkl.read_bytes())
    edit(info)
    pkl.write_bytes(pickle.dumps(info))


def test_frame_model(adapter, frame):
    assert isinstance(adapter, Adapter) and adapter.list_frames() == [TOKEN]
    assert frame.scene_id == "n015-2018-07-24-11-22-45+0800" and frame.timestamp == 1532402927647951
    assert [c.name for c in frame.cameras] == list(NUSCENES_CAMERAS)
    assert all((c.width, c.height) == (1600, 900) and os.path.isfile(c.image_path) for c in frame.cameras)
    assert frame.points().shape == (34688, 5)
    # 69 instances, one of them (label -1) not a detection class
    assert len(frame.gt) == 68 and set(frame.gt.classes) <= set(CLASSES)
    assert len(set(frame.gt.ids)) == 68
    assert np.all(frame.gt.boxes[:, 6] >= -np.pi) and np.all(frame.gt.boxes[:, 6] < np.pi)


def test_every_box_centre_projects_into_an_image(frame):
    seen = np.zeros(len(frame.gt), dtype=bool)
    for cam in frame.cameras:
        uv, depth = project_points(frame.gt.boxes[:, :3], cam.K, cam.lidar2cam)
        seen |= in_image(uv, depth, cam.width, cam.height)
    assert seen.all()


def test_projected_centres_match_stored_center_2d(frame, raw_entry):
    """cam_instances.center_2d is mmdetection3d's projection of the box centre: pins centre z, K, lidar2cam."""
    matched = 0
    for cam in frame.cameras:
        uv, depth = project_points(frame.gt.boxes[:, :3], cam.K, cam.lidar2cam)
        for inst in raw_entry["cam_instances"][cam.name]:
            err = np.linalg.norm(uv - np.asarray(inst["center_2d"]), axis=1)
            err[depth <= 0] = np.inf
            k = int(np.argmin(err))
            assert err[k] < 1.0 and abs(depth[k] - inst["depth"]) < 1e-3
            matched += 1
    assert matched == 84


def test_point_counts_match_num_lidar_pts(frame):
    counts = count_points_in_boxes(frame.points(), frame.gt.boxes)
    exact = np.mean(counts == frame.gt.num_points)
    close = np.mean(np.abs(counts - frame.gt.num_points) <= 2)
    assert exact >= 0.85 and close >= 0.95, (exact, close)
    # the same boxes with z read as the bottom face would match far worse
    bottom = frame.gt.boxes.copy()
    bottom[:, 2] += bottom[:, 5] / 2
    assert np.mean(count_points_in_boxes(frame.points(), bottom) == frame.gt.num_points) < 0.5


def test_velocity(frame, raw_entry):
    kept = [i for i in raw_entry["instances"] if i["bbox_label_3d"] >= 0]
    np.testing.assert_array_equal(frame.gt.velocity, np.array([i["velocity"] for i in kept], dtype=np.float64))
    assert np.isnan(frame.gt.velocity).any() and np.isfinite(frame.gt.velocity).any()


def test_annotations_2d(adapter, frame):
    ann = adapter.annotations_2d(TOKEN)
    assert len(ann) == 84 and {a["camera"] for a in ann} == set(NUSCENES_CAMERAS)
    assert {a["class_name"] for a in ann} <= set(CLASSES)
    for a in ann:
        assert 0 <= a["x1"] < a["x2"] <= 1600 and 0 <= a["y1"] < a["y2"] <= 900
    front = [a for a in ann if a["camera"] == "CAM_FRONT"]
    assert len(front) == 47
    assert len(NuScenesInfoAdapter(NUSCENES_DEMO, cameras=["CAM_BACK"]).annotations_2d(TOKEN)) == 10


def test_camera_selection_and_pickle(adapter):
    sub = NuScenesInfoAdapter(NUSCENES_DEMO, cameras=["CAM_BACK", "CAM_FRONT"])
    assert [c.name for c in sub.load(TOKEN).cameras] == ["CAM_BACK", "CAM_FRONT"]
    assert sub.fingerprint(TOKEN) != adapter.fingerprint(TOKEN)
    clone = pickle.loads(pickle.dumps(sub))
    assert clone.cameras == sub.cameras and clone.fingerprint(TOKEN) == sub.fingerprint(TOKEN)
    with pytest.raises(ConfigError, match="CAM_TOP"):
        NuScenesInfoAdapter(NUSCENES_DEMO, cameras=["CAM_TOP"])


def test_fingerprint_follows_sensor_files(info_copy):
    a = NuScenesInfoAdapter(info_copy)
    before = a.fingerprint(TOKEN)
    assert len(before) == 64 and before == NuScenesInfoAdapter(info_copy).fingerprint(TOKEN)
    lidar = next(info_copy.glob("*.pcd.bin"))
    st = lidar.stat()
    os.utime(lidar, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert a.fingerprint(TOKEN) != before


def test_files_resolve_under_samples_prefix(info_copy):
    """mmdetection3d's default layout: file names relative to <root>/samples/<channel>/."""
    for f in info_copy.glob("n015*__*"):
        channel = f.name.split("__")[1]
        (info_copy / "samples" / channel).mkdir(parents=True, exist_ok=True)
        f.rename(info_copy / "samples" / channel / f.name)
    frame = NuScenesInfoAdapter(info_copy).load(TOKEN)
    assert "samples/LIDAR_TOP" in frame.lidar_path and all("samples/CAM_" in c.image_path for c in frame.cameras)


# ------------------------------------------------------------------ bad input
def test_missing_image(info_copy):
    next(info_copy.glob("*CAM_BACK_LEFT*")).unlink()
    with pytest.raises(DataError, match="CAM_BACK_LEFT") as err:
        NuScenesInfoAdapter(info_copy).load(TOKEN)
    assert "image not found" in str(err.value)


def test_truncated_lidar(info_copy):
    lidar = next(info_copy.glob("*.pcd.bin"))
    lidar.write_bytes(lidar.read_bytes()[:-4])
    with pytest.raises(DataError, match="truncated") as err:
        NuScenesInfoAdapter(info_copy).load(TOKEN)
    assert lidar.name in str(err.value)


def test_unknown_category(info_copy):
    _rewrite_info(info_copy, lambda info: info["metainfo"]["categories"].update({"hovercraft": 10}))
    with pytest.raises(UnknownClassError, match="hovercraft"):
        NuScenesInfoAdapter(info_copy)


def test_duplicated_frame_ids(info_copy):
    _rewrite_info(info_copy, lambda info: info["data_list"].append(info["data_list"][0]))
    with pytest.raises(DataError, match="duplicated frame ids"):
        NuScenesInfoAdapter(info_copy)


def test_empty_info(info_copy):
    _rewrite_info(info_copy, lambda info: info["data_list"].clear())
    with pytest.raises(DataError, match="no frames"):
        NuScenesInfoAdapter(info_copy)


def test_non_positive_box_size(info_copy):
    _rewrite_info(info_copy, lambda info: info["data_list"][0]["instances"][3]["bbox_3d"].__setitem__(4, 0.0))
    with pytest.raises(DataError, match=r"instances \[3\]"):
        NuScenesInfoAdapter(info_copy).load(TOKEN)


def test_bad_calibration_shape(info_copy):
    def edit(info):
        info["data_list"][0]["images"]["CAM_FRONT"]["lidar2cam"] = [[1.0, 0.0, 0.0]]
    _rewrite_info(info_copy, edit)
    with pytest.raises(DataError, match="CAM_FRONT lidar2cam must be a finite"):
        NuScenesInfoAdapter(info_copy).load(TOKEN)


def test_info_file_choice(info_copy):
    pkl = next(info_copy.glob("*.pkl"))
    (info_copy / "other.pkl").write_bytes(pkl.read_bytes())
    with pytest.raises(DataError, match="exactly one"):
        NuScenesInfoAdapter(info_copy)
    assert NuScenesInfoAdapter(info_copy, info_file=pkl.name).list_frames() == [TOKEN]
    with pytest.raises(DataError, match="info file not found"):
        NuScenesInfoAdapter(info_copy, info_file="missing.pkl")
    (info_copy / "other.pkl").write_bytes(b"not a pickle")
    with pytest.raises(DataError, match="unreadable"):
        NuScenesInfoAdapter(info_copy, info_file="other.pkl")


def test_attributes_come_from_the_camera_instances(frame, raw_entry):
    """mmdetection3d's v2 infos put ``attr_label`` on the camera instances only: every box seen by a
    camera gets it (the real frame: all 68 boxes of a detection class), barriers and cones ''
    (mmdetection3d's 'None'), as the devkit's GT of the same annotations."""
    assert all("attr_label" not in i for i in raw_entry["instances"])
    pairs = Counter(zip(frame.gt.classes.tolist(), frame.gt.attributes.tolist()))
    assert pairs == {
        ("pedestrian", "pedestrian.moving"): 23, ("pedestrian", "pedestrian.standing"): 7, ("barrier", ""): 22,
        ("traffic_cone", ""): 3, ("car", "vehicle.stopped"): 4, ("car", "vehicle.moving"): 4,
        ("bicycle", "cycle.with_rider"): 1, ("truck", "vehicle.parked"): 1, ("truck", "vehicle.moving"): 1,
        ("bus", "vehicle.moving"): 1, ("construction_vehicle", "vehicle.stopped"): 1,
    }


def test_attributes_of_an_info_without_camera_labels(info_copy, caplog):
    """An instance's own ``attr_label`` is used; an info with none anywhere gives '' and says so once."""
    def strip(info):
        for insts in info["data_list"][0]["cam_instances"].values():
            for c in insts:
                del c["attr_label"]
    _rewrite_info(info_copy, strip)
    with caplog.at_level(logging.WARNING, logger="labelfactory.data.nuscenes_info"):
        adapter = NuScenesInfoAdapter(info_copy)
        assert set(adapter.load(TOKEN).gt.attributes) == {""}
        adapter.load(TOKEN)
    assert sum("no attr_label" in r.getMessage() for r in caplog.records) == 1
    _rewrite_info(info_copy, lambda info: info["data_list"][0]["instances"][0].update(attr_label=3))
    attrs = NuScenesInfoAdapter(info_copy).load(TOKEN).gt.attributes
    assert attrs[0] == "pedestrian.standing" and set(attrs[1:]) == {""}


def test_conflicting_or_unknown_attr_label(info_copy):
    _rewrite_info(info_copy, lambda info: info["data_list"][0]["instances"][0].update(attr_label=5))
    with pytest.raises(DataError, match=r"GT boxes \[0\] get different attributes"):
        NuScenesInfoAdapter(info_copy).load(TOKEN)
    _rewrite_info(info_copy, lambda info: info["data_list"][0]["instances"][0].update(attr_label=42))
    with pytest.raises(DataError, match="attr_label 42"):
        NuScenesInfoAdapter(info_copy).load(TOKEN)
