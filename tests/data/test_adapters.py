"""DatasetConfig, make_adapter and the shared adapter helpers."""

from __future__ import annotations

import importlib

import cv2
import numpy as np
import pydantic
import pytest

from tests.data.data_fixture_paths import KITTI, NUSCENES_DEMO
from labelfactory.data.adapters import Adapter, DatasetConfig, make_adapter
from labelfactory.data.checks import check_lidar_file, check_unique, fingerprint_of, read_image_size
from labelfactory.errors import DataError


def test_config_defaults_and_strictness():
    cfg = DatasetConfig()
    assert (cfg.kind, cfg.root, cfg.version) == ("synthetic", "data/synthetic", "v1.0-mini")
    assert (cfg.cameras, cfg.max_frames, cfg.synth) == ([], 0, {})
    assert DatasetConfig(kind="nuscenes-info").info_file == ""
    assert DatasetConfig(kind="nuscenes").version == "v1.0-mini"
    with pytest.raises(pydantic.ValidationError):
        DatasetConfig(rooot="x")
    with pytest.raises(pydantic.ValidationError):
        DatasetConfig(kind="waymo")
    with pytest.raises(pydantic.ValidationError):
        DatasetConfig(max_frames=-1)


@pytest.mark.parametrize("kind, root, n", [("kitti", KITTI, 2), ("nuscenes-info", NUSCENES_DEMO, 1)])
def test_make_adapter(kind, root, n):
    a = make_adapter(DatasetConfig(kind=kind, root=str(root), max_frames=1))
    assert isinstance(a, Adapter) and len(a.list_frames()) == 1
    assert len(make_adapter(DatasetConfig(kind=kind, root=str(root))).list_frames()) == n


def test_make_adapter_missing_root(tmp_path):
    with pytest.raises(DataError, match="not found"):
        make_adapter(DatasetConfig(kind="nuscenes", root=str(tmp_path / "nope")))


def test_synthetic_kind_refuses_a_foreign_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("not a dataset")
    with pytest.raises(DataError, match="no v1.0-\\* table folder"):
        make_adapter(DatasetConfig(kind="synthetic", root=str(tmp_path)))


def test_read_image_size_matches_decoder():
    for path in [*NUSCENES_DEMO.glob("*.jpg"), *(KITTI / "training" / "image_2").glob("*.png")]:
        h, w = cv2.imread(str(path)).shape[:2]
        assert read_image_size(path) == (w, h)


def test_read_image_size_errors(tmp_path):
    with pytest.raises(DataError, match="image not found"):
        read_image_size(tmp_path / "missing.png")
    (tmp_path / "bad.png").write_bytes(b"garbage")
    with pytest.raises(DataError, match="cannot be decoded"):
        read_image_size(tmp_path / "bad.png")


def test_check_helpers(tmp_path):
    with pytest.raises(DataError, match=r"duplicated frame ids \['a'\]"):
        check_unique(["a", "b", "a"], "x")
    with pytest.raises(DataError, match="no frames"):
        check_unique([], "x")
    path = tmp_path / "p.bin"
    np.zeros((3, 4), np.float32).tofile(path)
    check_lidar_file(path, "kitti_bin")
    with pytest.raises(DataError, match="48 bytes, not a positive multiple of 20"):
        check_lidar_file(path, "nuscenes_bin")
    # fingerprints never raise; a missing file still changes the hash
    assert fingerprint_of("k", {"a": 1}, [path]) != fingerprint_of("k", {"a": 1}, [tmp_path / "gone"])
    assert fingerprint_of("k", {"a": np.int64(1)}, []) == fingerprint_of("k", {"a": 1}, [])


def test_synthetic_kind_generates_missing_dataset(tmp_path):
    synthetic = importlib.import_module("labelfactory.data.synthetic")
    if not hasattr(synthetic, "generate"):
        pytest.skip("labelfactory.data.synthetic.generate is not available yet")
    root = tmp_path / "synthetic"
    a = make_adapter(DatasetConfig(kind="synthetic", root=str(root), synth={"frames": 2, "scenes": 1, "seed": 0}))
    frames = a.list_frames()
    assert a.name == "synthetic" and len(frames) == 2
    frame = a.load(frames[0])
    assert frame.points().shape[0] > 0 and len(frame.cameras) > 0
    assert not list(tmp_path.glob(".synthetic.tmp-*"))
    # a second call finds the tables and does not regenerate
    assert make_adapter(DatasetConfig(kind="synthetic", root=str(root))).list_frames() == frames
