"""nuScenes table adapter on an official-layout v1.0 table set built from the real demo frame.

The tables hold the demo frame's boxes in the GLOBAL frame (wlh + quaternions) and camera ego
poses of their own; reading them back must give the info adapter's frame to 1e-4, which pins
both conversions (global -> lidar boxes, camera-time lidar2cam) against each other.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from tests.data.data_fixture_paths import NUSCENES_DEMO
from labelfactory.data.adapters import Adapter, DatasetConfig, make_adapter
from labelfactory.data.nuscenes import NUSCENES_CAMERAS, NuScenesAdapter
from labelfactory.data.nuscenes_info import NuScenesInfoAdapter
from labelfactory.errors import DataError, UnknownClassError
from labelfactory.geometry.boxes import count_points_in_boxes, normalize_yaw
from tests.data.nuscenes_table_builder import build_tables, read_table, write_tables


@pytest.fixture(scope="module")
def info_frame():
    a = NuScenesInfoAdapter(NUSCENES_DEMO)
    return a.load(a.list_frames()[0])


@pytest.fixture(scope="module")
def adapter(nuscenes_tables) -> NuScenesAdapter:
    return make_adapter(DatasetConfig(kind="nuscenes", root=str(nuscenes_tables.root), version="v1.0-mini"))


def _edit_table(tables, name, edit) -> None:
    records = read_table(tables.table_dir, name)
    edit(records)
    write_tables(tables.table_dir, {name: records})


def test_frames_in_scene_time_order(adapter, nuscenes_tables):
    assert isinstance(adapter, Adapter) and adapter.name == "nuscenes"
    assert adapter.list_frames() == list(nuscenes_tables.samples)
    frames = [adapter.load(f) for f in adapter.list_frames()]
    assert [f.timestamp for f in frames] == sorted(f.timestamp for f in frames)
    assert {f.scene_id for f in frames} == {"scene-0061"}
    assert NuScenesAdapter(nuscenes_tables.root, max_frames=2).list_frames() == list(nuscenes_tables.samples[:2])


def test_matches_info_adapter(adapter, nuscenes_tables, info_frame):
    frame = adapter.load(nuscenes_tables.samples[1])
    assert frame.frame_id == info_frame.frame_id and frame.timestamp == info_frame.timestamp
    assert frame.lidar_format == "nuscenes_bin" and frame.dataset == "nuscenes"
    np.testing.assert_allclose(frame.gt.boxes[:, :6], info_frame.gt.boxes[:, :6], atol=1e-4)
    assert np.abs(normalize_yaw(frame.gt.boxes[:, 6] - info_frame.gt.boxes[:, 6])).max() < 1e-4
    assert list(frame.gt.classes) == list(info_frame.gt.classes)
    np.testing.assert_array_equal(frame.gt.num_points, info_frame.gt.num_points)
    np.testing.assert_allclose(frame.gt.velocity, info_frame.gt.velocity, atol=1e-4)  # NaN where NaN
    assert list(frame.gt.attributes) == list(info_frame.gt.attributes) and sum(a != "" for a in frame.gt.attributes) > 40
    assert all(len(i) == 32 for i in frame.gt.ids)  # annotation tokens
    np.testing.assert_allclose(frame.lidar2ego, info_frame.lidar2ego, atol=1e-6)
    np.testing.assert_allclose(frame.ego2global, info_frame.ego2global, atol=1e-4)
    assert [c.name for c in frame.cameras] == list(NUSCENES_CAMERAS) == [c.name for c in info_frame.cameras]
    for cam, ref in zip(frame.cameras, info_frame.cameras):
        np.testing.assert_allclose(cam.K, ref.K, atol=1e-9)
        np.testing.assert_allclose(cam.lidar2cam, ref.lidar2cam, atol=1e-5)
        assert (cam.width, cam.height) == (ref.width, ref.height) == (1600, 900)
    counts = count_points_in_boxes(frame.points(), frame.gt.boxes)
    assert np.mean(counts == frame.gt.num_points) >= 0.85


def test_velocity_at_track_ends_is_one_sided(adapter, nuscenes_tables, info_frame):
    """Neighbour keyframes hold only the tracked annotations; their one-sided difference is the same velocity."""
    tracked = np.isfinite(info_frame.gt.velocity[:, 0])
    for token in (nuscenes_tables.samples[0], nuscenes_tables.samples[2]):
        frame = adapter.load(token)
        assert len(frame.gt) == tracked.sum()
        np.testing.assert_allclose(frame.gt.velocity, info_frame.gt.velocity[tracked], atol=1e-4)


def test_scenes_sort_by_name(nuscenes_tables_copy):
    t = nuscenes_tables_copy
    _edit_table(t, "scene", lambda recs: recs.append({**recs[0], "token": "s2", "name": "scene-0001"}))
    _edit_table(t, "sample", lambda recs: recs[2].update(scene_token="s2"))
    a = NuScenesAdapter(t.root)
    assert a.list_frames() == [t.samples[2], t.samples[0], t.samples[1]]
    assert a.load(t.samples[2]).scene_id == "scene-0001"


@pytest.mark.parametrize("dt, finite", [(1.4, True), (1.6, False)])
def test_velocity_time_gap(tmp_path, dt, finite):
    """box_velocity: NaN beyond 1.5 s one-sided / 3 s centred."""
    tables = build_tables(NUSCENES_DEMO, tmp_path / "nuscenes", dt=dt)
    a = NuScenesAdapter(tables.root)
    for token in tables.samples:
        vel = a.load(token).gt.velocity
        assert np.isfinite(vel).any() == finite


def test_annotations_2d_empty_and_pickle(adapter, nuscenes_tables):
    assert adapter.annotations_2d(nuscenes_tables.samples[1]) == []
    clone = pickle.loads(pickle.dumps(adapter))
    assert clone.list_frames() == adapter.list_frames()
    assert clone.fingerprint(nuscenes_tables.samples[1]) == adapter.fingerprint(nuscenes_tables.samples[1])


def test_fingerprint_follows_annotations(nuscenes_tables_copy):
    t = nuscenes_tables_copy
    before = NuScenesAdapter(t.root).fingerprint(t.samples[1])
    assert before != NuScenesAdapter(t.root).fingerprint(t.samples[0])
    def edit(recs):
        own = next(r for r in recs if r["sample_token"] == t.samples[1])
        own["num_lidar_pts"] += 1
        # a neighbour's point count is not read by this frame, its translation is (velocity)
        next(r for r in recs if r["sample_token"] == t.samples[2])["num_lidar_pts"] += 1
    _edit_table(t, "sample_annotation", edit)
    after = NuScenesAdapter(t.root).fingerprint(t.samples[1])
    assert after != before
    def move_neighbour(recs):
        next(r for r in recs if r["sample_token"] == t.samples[2])["translation"][0] += 1.0
    _edit_table(t, "sample_annotation", move_neighbour)
    assert NuScenesAdapter(t.root).fingerprint(t.samples[1]) != after


def test_camera_subset(nuscenes_tables):
    a = NuScenesAdapter(nuscenes_tables.root, cameras=["CAM_FRONT"])
    assert [c.name for c in a.load(nuscenes_tables.samples[1]).cameras] == ["CAM_FRONT"]


def test_synthetic_kind_reads_existing_tables(nuscenes_tables):
    """kind=synthetic generates only when no v1.0-* folder exists; here it just reads the one there."""
    a = make_adapter(DatasetConfig(kind="synthetic", root=str(nuscenes_tables.root)))
    assert isinstance(a, NuScenesAdapter) and a.name == "synthetic" and a.version == "v1.0-mini"
    assert a.load(nuscenes_tables.samples[1]).dataset == "synthetic"


# ------------------------------------------------------------------ bad input
def test_missing_table(nuscenes_tables_copy):
    (nuscenes_tables_copy.table_dir / "category.json").unlink()
    with pytest.raises(DataError, match="category.json is missing"):
        NuScenesAdapter(nuscenes_tables_copy.root)


def test_missing_version_folder(nuscenes_tables):
    with pytest.raises(DataError, match=r"'v1.0-trainval' not found \(found \['v1.0-mini'\]\)"):
        NuScenesAdapter(nuscenes_tables.root, version="v1.0-trainval")


def test_missing_lidar_file(nuscenes_tables_copy):
    lidar = next((nuscenes_tables_copy.root / "samples" / "LIDAR_TOP").glob("*.bin"))
    lidar.unlink()
    with pytest.raises(DataError, match="lidar file not found") as err:
        NuScenesAdapter(nuscenes_tables_copy.root).load(nuscenes_tables_copy.samples[1])
    assert lidar.name in str(err.value)


def test_missing_image(nuscenes_tables_copy):
    next((nuscenes_tables_copy.root / "samples" / "CAM_BACK").glob("*.jpg")).unlink()
    with pytest.raises(DataError, match="CAM_BACK"):
        NuScenesAdapter(nuscenes_tables_copy.root).load(nuscenes_tables_copy.samples[1])


def test_truncated_lidar_file(nuscenes_tables_copy):
    lidar = next((nuscenes_tables_copy.root / "samples" / "LIDAR_TOP").glob("*.bin"))
    lidar.write_bytes(lidar.read_bytes()[:-8])
    with pytest.raises(DataError, match="truncated"):
        NuScenesAdapter(nuscenes_tables_copy.root).load(nuscenes_tables_copy.samples[1])


def test_unknown_category(nuscenes_tables_copy):
    _edit_table(nuscenes_tables_copy, "category", lambda recs: recs[0].update(name="vehicle.hovercraft"))
    with pytest.raises(UnknownClassError, match="vehicle.hovercraft") as err:
        NuScenesAdapter(nuscenes_tables_copy.root)
    assert "category.json" in str(err.value)


def test_duplicated_sample(nuscenes_tables_copy):
    _edit_table(nuscenes_tables_copy, "sample", lambda recs: recs.append(dict(recs[1])))
    with pytest.raises(DataError, match="duplicated frame ids"):
        NuScenesAdapter(nuscenes_tables_copy.root)


def test_non_positive_size(nuscenes_tables_copy):
    def edit(recs):
        recs[len(recs) // 2]["size"] = [0.0, 4.0, 1.5]
    _edit_table(nuscenes_tables_copy, "sample_annotation", edit)
    a = NuScenesAdapter(nuscenes_tables_copy.root)
    with pytest.raises(DataError, match="non-positive"):
        for token in a.list_frames():
            a.load(token)


def test_bad_intrinsics_and_dangling_tokens(nuscenes_tables_copy):
    t = nuscenes_tables_copy
    _edit_table(t, "calibrated_sensor", lambda recs: recs[1].update(camera_intrinsic=[[1.0, 0.0], [0.0, 1.0]]))
    with pytest.raises(DataError, match="camera_intrinsic of CAM_FRONT must be 3x3"):
        NuScenesAdapter(t.root).load(t.samples[1])
    _edit_table(t, "ego_pose", lambda recs: recs.pop(0))
    with pytest.raises(DataError, match="missing record or field"):
        NuScenesAdapter(t.root).load(t.samples[1])


def test_attribute_rules_are_the_devkits(nuscenes_tables_copy):
    """One attribute token: its name; none: ''; more than one: an error as in the devkit's load_gt;
    a token missing from attribute.json (or no attribute.json): an error naming it."""
    t = nuscenes_tables_copy
    frame = NuScenesAdapter(t.root).load(t.samples[1])
    anns = {a["token"]: a for a in read_table(t.table_dir, "sample_annotation")}
    names = {a["token"]: a["name"] for a in read_table(t.table_dir, "attribute")}
    expected = [names[anns[i]["attribute_tokens"][0]] if anns[i]["attribute_tokens"] else "" for i in frame.gt.ids]
    assert list(frame.gt.attributes) == expected and "" in expected and "vehicle.moving" in expected
    own = frame.gt.ids[[k for k, a in enumerate(expected) if a][0]]
    def two(recs):
        next(r for r in recs if r["token"] == own)["attribute_tokens"].append(next(iter(names)))
    _edit_table(t, "sample_annotation", two)
    with pytest.raises(DataError, match="2 attribute tokens"):
        NuScenesAdapter(t.root).load(t.samples[1])
    _edit_table(t, "sample_annotation", lambda recs: next(r for r in recs if r["token"] == own)["attribute_tokens"].pop())
    (t.table_dir / "attribute.json").unlink()
    with pytest.raises(DataError, match="not in attribute.json"):
        NuScenesAdapter(t.root).load(t.samples[1])


def test_empty_dataset(nuscenes_tables_copy):
    _edit_table(nuscenes_tables_copy, "sample", lambda recs: recs.clear())
    with pytest.raises(DataError, match="no frames"):
        NuScenesAdapter(nuscenes_tables_copy.root)
