"""nuscenes-annotations: the four tables next to copies of the others read back with the nuScenes adapter."""

from __future__ import annotations

import json
import shutil

import numpy as np

from labelfactory.classes import CLASSES
from labelfactory.data.nuscenes import NUSCENES_CATEGORIES, REQUIRED_TABLES, NuScenesAdapter
from labelfactory.eval.export import default_attributes, lidar_to_global
from labelfactory.export.nuscenes_annotations import EXPORT_CATEGORIES, write
from labelfactory.export.pool import points_in

from .conftest import same_yaw

VERSION = "v1.0-synthetic"
EXPORTED = ("sample_annotation", "instance", "category", "attribute")


def test_every_class_has_a_category_that_maps_back():
    assert set(EXPORT_CATEGORIES) == set(CLASSES)
    for cls, name in EXPORT_CATEGORIES.items():
        assert NUSCENES_CATEGORIES.to_class(name) == cls


def test_round_trip_through_the_nuscenes_adapter(pool, tiny_dataset, tmp_path):
    root = tmp_path / "pool_dataset"
    tables = root / VERSION
    (tmp_path / "export").mkdir()
    paths = write(pool, tmp_path / "export")
    assert sorted(p.name for p in paths) == sorted(f"{t}.json" for t in EXPORTED)
    tables.mkdir(parents=True)
    for t in REQUIRED_TABLES:
        if t not in EXPORTED:
            shutil.copyfile(tiny_dataset / VERSION / f"{t}.json", tables / f"{t}.json")
    for p in paths:
        shutil.copyfile(p, tables / p.name)
    for sub in ("samples", "sweeps"):
        if (tiny_dataset / sub).exists():
            (root / sub).symlink_to(tiny_dataset / sub)

    adapter = NuScenesAdapter(root, VERSION)
    attrs = []
    assert adapter.list_frames() == [f.frame_id for f in pool.frames]
    for frame, b in pool:
        back = adapter.load(frame.frame_id)
        assert len(back.gt) == len(b)
        assert list(back.gt.classes) == list(b.classes)
        np.testing.assert_allclose(back.gt.boxes[:, :6], b.boxes[:, :6], atol=1e-6)
        assert same_yaw(back.gt.boxes[:, 6], b.boxes[:, 6])
        np.testing.assert_array_equal(back.gt.num_points, points_in(frame, b))
        assert np.isnan(back.gt.velocity).all()  # no tracks: velocity unknown, never 0
        attrs.extend(zip(back.gt.classes, back.gt.attributes))
    # attributes from the pool's speed (the unknown ones: the class's most frequent), none for cones and barriers
    _, _, _, vel = lidar_to_global(b.boxes, b.velocity, frame.lidar2ego, frame.ego2global)
    expected = [("" if c in ("traffic_cone", "barrier") else a)
                for c, a in zip(b.classes, default_attributes(b.classes, vel))]
    assert [a for _, a in attrs[-len(b):]] == expected
    assert {a for c, a in attrs if c in ("traffic_cone", "barrier")} <= {""} and {a for _, a in attrs} - {""}
    anns = json.loads((tables / "sample_annotation.json").read_text())
    assert len({a["token"] for a in anns}) == pool.num_rows


def test_tokens_are_deterministic(pool, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = write(pool, tmp_path / "a")
    b = write(pool, tmp_path / "b")
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
    assert len(json.loads(a[0].read_text())) == pool.num_rows > 0
