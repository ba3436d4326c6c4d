"""The ``folder`` dataset kind on the real KITTI frames re-laid out as a rig export, through ingest
and the DAG up to gbs, and every kind of bad input with a message naming the file and the fix."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from labelfactory.data.adapters import Adapter, DatasetConfig, make_adapter
from labelfactory.data.folder import FolderAdapter
from labelfactory.data.frame import Frame
from labelfactory.data.kitti import KittiAdapter
from labelfactory.errors import DataError, UnknownClassError
from tests.data.data_fixture_paths import KITTI


FRAMES = ("sweep-0", "sweep-1")


def export_kitti_as_folder(root: Path, source: str, labels: bool = True) -> tuple[Path, Frame]:
    """KITTI frame ``source`` in the folder layout, twice (frames :data:`FRAMES`, one rig
    calibration): calib.json, lidar/, images/CAM2/, poses.json (``sweep-1`` first in time) and
    labels/ (the KITTI adapter's GT boxes plus a ``DontCare`` that calib "categories" drops)."""
    ref = KittiAdapter(KITTI).load(source)
    cam = ref.camera("CAM2")
    (root / "lidar").mkdir(parents=True)
    (root / "images" / "CAM2").mkdir(parents=True)
    calib = {"lidar_format": "kitti_bin", "categories": {"Van": "car", "DontCare": None},
             "cameras": [{"name": "CAM2", "K": cam.K.tolist(), "width": cam.width, "height": cam.height,
                          "lidar_to_camera": cam.lidar2cam.tolist()}]}
    (root / "calib.json").write_text(json.dumps(calib))
    poses = {}
    for k, frame_id in enumerate(FRAMES):
        shutil.copy(ref.lidar_path, root / "lidar" / f"{frame_id}.bin")
        shutil.copy(cam.image_path, root / "images" / "CAM2" / f"{frame_id}.png")
        pose = np.eye(4)
        pose[:3, 3] = (10.0 * k, 0.0, 0.0)
        poses[frame_id] = {"ego_to_world": pose.tolist(), "timestamp_us": 1_000 * (len(FRAMES) - k), "scene": "drive"}
        if labels:
            (root / "labels").mkdir(exist_ok=True)
            recs = [{"class": c, "box": b.tolist(), "id": f"{frame_id}:{i}"} for i, (c, b) in enumerate(zip(ref.gt.classes, ref.gt.boxes))]
            recs.append({"class": "DontCare", "box": [1, 1, 1, 1, 1, 1, 0]})
            (root / "labels" / f"{frame_id}.json").write_text(json.dumps(recs))
    (root / "poses.json").write_text(json.dumps(poses))
    return root, ref


@pytest.fixture
def folder(tmp_path) -> tuple[Path, Frame]:
    return export_kitti_as_folder(tmp_path / "rig", KittiAdapter(KITTI).list_frames()[0])


@pytest.mark.parametrize("source", KittiAdapter(KITTI).list_frames())
def test_folder_frames_equal_the_kitti_frames(tmp_path, source):
    root, ref = export_kitti_as_folder(tmp_path / "rig", source)
    adapter = make_adapter(DatasetConfig(kind="folder", root=str(root)))
    assert isinstance(adapter, FolderAdapter) and isinstance(adapter, Adapter)
    assert adapter.list_frames() == list(FRAMES[::-1])  # ordered by the timestamps of poses.json
    for k, frame_id in enumerate(FRAMES):
        got = adapter.load(frame_id)
        assert (got.scene_id, got.timestamp, got.lidar_format) == ("drive", 1_000 * (len(FRAMES) - k), "kitti_bin")
        np.testing.assert_array_equal(got.points(), ref.points())
        np.testing.assert_array_equal(got.camera("CAM2").K, ref.camera("CAM2").K)
        np.testing.assert_array_equal(got.camera("CAM2").lidar2cam, ref.camera("CAM2").lidar2cam)
        assert (got.cameras[0].width, got.cameras[0].height) == (ref.cameras[0].width, ref.cameras[0].height)
        assert got.ego2global[0, 3] == 10.0 * k
        np.testing.assert_array_equal(got.gt.boxes, ref.gt.boxes)
        assert got.gt.classes.tolist() == ref.gt.classes.tolist()
        assert got.gt.ids.tolist() == [f"{frame_id}:{i}" for i in range(len(ref.gt))]
        np.testing.assert_array_equal(got.gt.num_points, ref.gt.num_points)
        assert len(got.gt) > 0 and adapter.annotations_2d(frame_id) == []
    assert adapter.fingerprint(FRAMES[0]) != adapter.fingerprint(FRAMES[1])


def test_defaults_without_poses_or_labels(tmp_path):
    root, _ = export_kitti_as_folder(tmp_path / "rig", KittiAdapter(KITTI).list_frames()[1], labels=False)
    (root / "poses.json").unlink()
    adapter = FolderAdapter(root, max_frames=1)
    frame = adapter.load(adapter.list_frames()[0])
    assert adapter.list_frames() == list(FRAMES[:1])
    assert (frame.scene_id, frame.timestamp, len(frame.gt)) == ("rig", 0, 0)
    np.testing.assert_array_equal(frame.ego2global, np.eye(4))


def test_fingerprint_follows_the_labels(folder):
    root, _ = folder
    adapter = FolderAdapter(root)
    frame_id = FRAMES[0]
    before = adapter.fingerprint(frame_id)
    (root / "labels" / f"{frame_id}.json").write_text("[]")
    assert adapter.fingerprint(frame_id) != before and len(adapter.load(frame_id).gt) == 0


def _edit_calib(root: Path, edit) -> None:
    calib = json.loads((root / "calib.json").read_text())
    edit(calib)
    (root / "calib.json").write_text(json.dumps(calib))


@pytest.mark.parametrize("edit, what, fix", [
    (lambda c: c["cameras"][0].pop("K"), "cameras[0] (CAM2) has no 'K'", "add cameras[0] (CAM2).K"),
    (lambda c: c.pop("cameras"), "calib has no 'cameras'", "add calib.cameras"),
    (lambda c: c["cameras"][0].pop("width"), "has no 'width'", "add cameras[0] (CAM2).width"),
    (lambda c: c["cameras"][0].update(lidar_to_camera=[[1, 0], [0, 1]]), "lidar_to_camera must be a finite 4x4", "4 rows"),
    (lambda c: c.update(lidar_format="ply"), "lidar_format 'ply' is not a known format", "kitti_bin"),
    (lambda c: c.update(categories={"Van": "minivan"}), "categories must map", "classes among"),
])
def test_bad_calibration_names_the_file_and_the_fix(folder, edit, what, fix):
    root, _ = folder
    _edit_calib(root, edit)
    with pytest.raises(DataError) as err:
        FolderAdapter(root)
    assert what in err.value.message and fix in err.value.fix
    assert err.value.where == str(root / "calib.json")


def test_missing_or_broken_calibration_file(folder):
    root, _ = folder
    (root / "calib.json").write_text("[]")
    with pytest.raises(DataError, match="must hold a JSON object"):
        FolderAdapter(root)
    (root / "calib.json").write_text("{not json")
    with pytest.raises(DataError, match="not readable JSON") as err:
        FolderAdapter(root)
    assert err.value.where == str(root / "calib.json")
    (root / "calib.json").unlink()
    with pytest.raises(DataError, match="calibration file not found") as err:
        FolderAdapter(root)
    assert "calib.json" in err.value.fix


def test_wrong_point_file_size(folder):
    root, _ = folder
    frame_id = FRAMES[1]
    path = root / "lidar" / f"{frame_id}.bin"
    path.write_bytes(path.read_bytes()[:-6])
    adapter = FolderAdapter(root)
    adapter.load(FRAMES[0])
    with pytest.raises(DataError, match="not a positive multiple of 16 \\(kitti_bin\\)") as err:
        adapter.load(frame_id)
    assert err.value.where == str(path) and "lidar_format in calib.json" in err.value.fix


def test_missing_image(folder):
    root, _ = folder
    frame_id = FRAMES[0]
    (root / "images" / "CAM2" / f"{frame_id}.png").unlink()
    with pytest.raises(DataError, match="image of camera 'CAM2' not found") as err:
        FolderAdapter(root).load(frame_id)
    assert f"images/CAM2/{frame_id}" in err.value.where and f"images/CAM2/{frame_id}.jpg" in err.value.fix


def test_bad_labels(folder):
    root, _ = folder
    frame_id = FRAMES[0]
    label = root / "labels" / f"{frame_id}.json"
    label.write_text(json.dumps([{"class": "car", "box": [0, 0, 0, 4, 2]}]))
    with pytest.raises(DataError, match="box must be 7 finite numbers") as err:
        FolderAdapter(root).load(frame_id)
    assert str(label) in err.value.where
    label.write_text(json.dumps([{"class": "Tractor", "box": [0, 0, 0, 4, 2, 1.5, 0]}]))
    with pytest.raises(UnknownClassError, match="'Tractor'") as err:
        FolderAdapter(root).load(frame_id)
    assert "categories" in err.value.fix
    label.unlink()
    with pytest.raises(DataError, match="label file not found") as err:
        FolderAdapter(root).load(frame_id)
    assert err.value.where == str(label) and "write []" in err.value.fix


def test_bad_folder_layout(tmp_path, folder):
    with pytest.raises(DataError, match="dataset folder not found"):
        FolderAdapter(tmp_path / "nope")
    root, _ = folder
    shutil.rmtree(root / "lidar")
    with pytest.raises(DataError, match="no lidar/ folder"):
        FolderAdapter(root)
    (root / "lidar").mkdir()
    with pytest.raises(DataError, match="no frames"):
        FolderAdapter(root)


def test_folder_runs_through_ingest_and_gbs(folder, tmp_path):
    from labelfactory.config import load_config
    from labelfactory.data.rows import frame_from_row
    from labelfactory.runtime.runner import Runner
    from labelfactory.store.shards import read_stage

    root, ref = folder
    run_dir = tmp_path / "run"
    cfg = load_config(None, [f'run.dir="{run_dir}"', "run.shard_size=1", 'dataset.kind="folder"', f'dataset.root="{root}"'])
    assert cfg.dataset.kind == "folder"
    runner = Runner(cfg)
    try:
        runner.run(until="gbs")
    finally:
        runner.close()
    frames = read_stage(run_dir / "ingest")
    assert frames.column("frame_id").to_pylist() == list(FRAMES[::-1])
    for row in frames.to_pylist():
        frame = frame_from_row(row)
        np.testing.assert_allclose(frame.gt.boxes, ref.gt.boxes, rtol=0, atol=1e-5)
        assert frame.dataset == "folder" and frame.lidar_format == "kitti_bin"
    assert read_stage(run_dir / "detect2d").num_rows > 0
    gbs = read_stage(run_dir / "gbs")
    assert gbs.num_rows > 0 and set(gbs.column("frame_id").to_pylist()) == set(FRAMES)


def test_cli_run_refuses_a_missing_image_naming_it(folder, tmp_path):
    from tests.distributed.pipeline import invoke

    root, _ = folder
    image = root / "images" / "CAM2" / f"{FRAMES[1]}.png"
    image.unlink()
    result = invoke("run", "--until", "ingest", "--set", f'run.dir="{tmp_path / "run"}"', "--set", 'dataset.kind="folder"',
                    "--set", f'dataset.root="{root}"')
    assert result.exit_code == 1, result.output
    assert "image of camera 'CAM2' not found" in result.output and FRAMES[1] in result.output
    assert "Traceback" not in result.output


def test_a_key_of_another_kind_is_a_config_error(folder, tmp_path):
    from tests.distributed.pipeline import invoke

    root, _ = folder
    result = invoke("config", "--set", 'dataset.kind="folder"', "--set", f'dataset.root="{root}"',
                    "--set", 'dataset.version="v1.0-mini"')
    assert result.exit_code == 2 and "dataset.version: unknown key" in result.output
    result = invoke("config", "--set", 'dataset.kind="waymo"')
    assert result.exit_code == 2 and "dataset.kind" in result.output and "'folder'" in result.output
