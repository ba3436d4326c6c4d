"""The synthetic generator: official nuScenes layout, determinism, LiDAR/box consistency,
camera consistency, layout statistics, and the nuScenes adapter reading it."""

from __future__ import annotations

import json
import pickle
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from labelfactory.classes import CLASSES
from labelfactory.data.nuscenes import NuScenesAdapter
from labelfactory.data.synthetic import generate
from labelfactory.data.synthetic.assets import SceneAssets
from labelfactory.data.synthetic.cameras import make_rig
from labelfactory.data.synthetic.generator import frames_per_scene, iter_scenes, lidar_frame
from labelfactory.data.synthetic.render import CameraRenderer
from labelfactory.data.synthetic.scene import GAP, ego_box, sample_scene, simulate
from labelfactory.data.synthetic.writer import TABLES
from labelfactory.geometry.poses import invert_pose, pose_matrix
from labelfactory.geometry.rotations import quaternion_to_matrix, yaw_of
from labelfactory.errors import ConfigError
from labelfactory.geometry.boxes import count_points_in_boxes, normalize_yaw, points_in_boxes, transform_points
from labelfactory.geometry.iou import bev_overlap_area
from labelfactory.geometry.projection import box_to_image_rect, in_image, project_points
from tests.data.data_fixture_paths import NUSCENES_DEMO

FRAMES, SCENES, SEED, WIDTH, HEIGHT = 4, 2, 11, 160, 90
VERSION = "v1.0-synthetic"

#: Official nuScenes v1.0 fields of every table.
FIELDS = {
    "category": {"token", "name", "description", "index"},
    "attribute": {"token", "name", "description"},
    "visibility": {"token", "level", "description"},
    "instance": {"token", "category_token", "nbr_annotations", "first_annotation_token", "last_annotation_token"},
    "sensor": {"token", "channel", "modality"},
    "calibrated_sensor": {"token", "sensor_token", "translation", "rotation", "camera_intrinsic"},
    "ego_pose": {"token", "timestamp", "rotation", "translation"},
    "log": {"token", "logfile", "vehicle", "date_captured", "location"},
    "scene": {"token", "log_token", "nbr_samples", "first_sample_token", "last_sample_token", "name", "description"},
    "sample": {"token", "timestamp", "prev", "next", "scene_token"},
    "sample_data": {"token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "fileformat",
                    "is_key_frame", "height", "width", "filename", "prev", "next"},
    "sample_annotation": {"token", "sample_token", "instance_token", "attribute_tokens", "visibility_token",
                          "translation", "size", "rotation", "prev", "next", "num_lidar_pts", "num_radar_pts"},
    "map": {"token", "log_tokens", "category", "filename"},
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("synth") / "a", frames=FRAMES, scenes=SCENES, seed=SEED,
                    width=WIDTH, height=HEIGHT)


@pytest.fixture(scope="module")
def tables(dataset) -> dict[str, list[dict]]:
    return {name: json.loads((dataset / VERSION / f"{name}.json").read_text()) for name in TABLES}


@pytest.fixture(scope="module")
def lidar_sweeps(dataset, tables):
    """Per LIDAR_TOP keyframe: (points (P, 5), lidar2global (4, 4), annotations, scene index)."""
    index = {name: {r["token"]: r for r in tables[name]} for name in ("calibrated_sensor", "ego_pose", "sensor", "scene")}
    samples = {r["token"]: r for r in tables["sample"]}
    anns: dict[str, list[dict]] = {}
    for a in tables["sample_annotation"]:
        anns.setdefault(a["sample_token"], []).append(a)
    out = []
    for sd in tables["sample_data"]:
        calib = index["calibrated_sensor"][sd["calibrated_sensor_token"]]
        if index["sensor"][calib["sensor_token"]]["channel"] != "LIDAR_TOP":
            continue
        ego = index["ego_pose"][sd["ego_pose_token"]]
        lidar2global = pose_matrix(ego["translation"], ego["rotation"]) @ pose_matrix(calib["translation"], calib["rotation"])
        points = np.fromfile(dataset / sd["filename"], dtype=np.float32).reshape(-1, 5)
        scene = index["scene"][samples[sd["sample_token"]]["scene_token"]]
        out.append((points, lidar2global, anns.get(sd["sample_token"], []), int(scene["name"].split("-")[1]) - 1))
    return out


def global_boxes(anns: list[dict]) -> np.ndarray:
    """(N, 7) GLOBAL boxes of sample_annotation records (size is w, l, h)."""
    if not anns:
        return np.zeros((0, 7))
    rot = quaternion_to_matrix(np.array([a["rotation"] for a in anns]))
    return np.array([[*a["translation"], a["size"][1], a["size"][0], a["size"][2], y] for a, y in zip(anns, yaw_of(rot))])


# ------------------------------------------------------------------------------ layout and tables


def test_same_seed_gives_identical_bytes_and_another_seed_differs(dataset, tmp_path):
    ticks = []
    again = generate(tmp_path / "b", frames=FRAMES, scenes=SCENES, seed=SEED, width=WIDTH, height=HEIGHT,
                     progress=ticks.append)
    assert ticks == [1] * FRAMES
    files = sorted(p.relative_to(dataset) for p in dataset.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert any(f.suffix == ".bin" for f in files) and any(f.suffix == ".json" for f in files)
    for rel in files:
        assert (dataset / rel).read_bytes() == (again / rel).read_bytes(), rel
    other = generate(tmp_path / "c", frames=2, scenes=1, seed=SEED + 1, width=WIDTH, height=HEIGHT)
    first = lambda root: sorted((root / "samples" / "LIDAR_TOP").iterdir())[0].read_bytes()  # noqa: E731
    assert first(other) != first(dataset)


def test_every_official_table_is_written_with_the_official_fields(tables):
    assert set(tables) == set(FIELDS)
    for name, records in tables.items():
        assert records, name
        for r in records:
            assert set(r) == FIELDS[name], (name, set(r) ^ FIELDS[name])
    names = {c["name"] for c in tables["category"]}
    for category in ("vehicle.car", "human.pedestrian.adult", "movable_object.trafficcone", "movable_object.barrier",
                     "vehicle.construction", "vehicle.trailer", "vehicle.truck", "vehicle.bus.rigid",
                     "vehicle.motorcycle", "vehicle.bicycle"):
        assert category in names
    assert {s["channel"] for s in tables["sensor"]} == {"LIDAR_TOP", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT",
                                                        "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"}


def test_tokens_resolve_and_links_are_consistent(dataset, tables):
    tok = {name: {r["token"]: r for r in records} for name, records in tables.items()}
    for name, records in tables.items():
        assert len(tok[name]) == len(records), f"duplicate tokens in {name}"

    def resolves(table: str, token: str, optional: bool = False) -> bool:
        return (optional and token == "") or token in tok[table]

    for s in tables["scene"]:
        assert resolves("log", s["log_token"])
        chain, cur = [], s["first_sample_token"]
        while cur:
            chain.append(cur)
            cur = tok["sample"][cur]["next"]
        assert chain[-1] == s["last_sample_token"] and len(chain) == s["nbr_samples"]
        assert all(tok["sample"][t]["scene_token"] == s["token"] for t in chain)
    assert sum(s["nbr_samples"] for s in tables["scene"]) == FRAMES == len(tables["sample"])
    assert [s["nbr_samples"] for s in tables["scene"]] == frames_per_scene(FRAMES, SCENES)
    for s in tables["sample"]:
        assert resolves("sample", s["prev"], True) and resolves("sample", s["next"], True)
    channels: dict[str, list[str]] = {}
    for sd in tables["sample_data"]:
        assert resolves("sample", sd["sample_token"]) and resolves("ego_pose", sd["ego_pose_token"])
        calib = tok["calibrated_sensor"][sd["calibrated_sensor_token"]]
        channel = tok["sensor"][calib["sensor_token"]]["channel"]
        channels.setdefault(sd["sample_token"], []).append(channel)
        assert (dataset / sd["filename"]).is_file() and sd["is_key_frame"]
        assert resolves("sample_data", sd["prev"], True) and resolves("sample_data", sd["next"], True)
        assert sd["timestamp"] == tok["sample"][sd["sample_token"]]["timestamp"]
        if channel.startswith("CAM"):
            assert (sd["width"], sd["height"], sd["fileformat"]) == (WIDTH, HEIGHT, "jpg")
            assert np.asarray(calib["camera_intrinsic"]).shape == (3, 3)
        else:
            assert sd["fileformat"] == "pcd" and sd["filename"].endswith(".pcd.bin") and calib["camera_intrinsic"] == []
    assert all(sorted(c) == sorted(tok["sensor"][s]["channel"] for s in tok["sensor"]) for c in channels.values())
    per_instance = Counter(a["instance_token"] for a in tables["sample_annotation"])
    for inst in tables["instance"]:
        assert resolves("category", inst["category_token"])
        assert per_instance[inst["token"]] == inst["nbr_annotations"]
        chain, cur = [], inst["first_annotation_token"]
        while cur:
            chain.append(cur)
            cur = tok["sample_annotation"][cur]["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1] == inst["last_annotation_token"]
        times = [tok["sample"][tok["sample_annotation"][t]["sample_token"]]["timestamp"] for t in chain]
        assert times == sorted(times)
    for a in tables["sample_annotation"]:
        assert resolves("sample", a["sample_token"]) and resolves("instance", a["instance_token"])
        assert resolves("visibility", a["visibility_token"])
        assert all(resolves("attribute", t) for t in a["attribute_tokens"])
        assert a["num_radar_pts"] == 0 and a["num_lidar_pts"] >= 0 and min(a["size"]) > 0
    for m in tables["map"]:
        assert all(resolves("log", t) for t in m["log_tokens"]) and (dataset / m["filename"]).is_file()


def test_rig_copies_the_real_nuscenes_calibration():
    info = pickle.loads((NUSCENES_DEMO / "n015-2018-07-24-11-22-45+0800.pkl").read_bytes())["data_list"][0]
    rig = make_rig(800, 450)
    np.testing.assert_allclose(rig.lidar2ego, info["lidar_points"]["lidar2ego"], atol=1e-6)
    for cam in rig.cameras:
        real = info["images"][cam.channel]
        np.testing.assert_allclose(cam.cam2ego, real["cam2ego"], atol=1e-6)
        K_real = np.asarray(real["cam2img"])[:3, :3]
        np.testing.assert_allclose(cam.K[[0, 1], [0, 1]], K_real[[0, 1], [0, 1]] / 2, rtol=1e-9)
        np.testing.assert_allclose(cam.K[:2, 2], (K_real[:2, 2] + 0.5) / 2 - 0.5, rtol=1e-9)


def test_bad_arguments_raise_config_errors(tmp_path):
    for kwargs in ({"frames": 1, "scenes": 2}, {"scenes": 0}, {"frames": 1000, "scenes": 1}, {"width": 8},
                   {"height": 10_000}, {"version": "synthetic"}):
        with pytest.raises(ConfigError):
            generate(tmp_path / "bad", **kwargs)
    assert not (tmp_path / "bad").exists()


# ------------------------------------------------------------------------------------ LiDAR


def test_sweeps_look_like_a_32_beam_scan(lidar_sweeps):
    for points, _, _, _ in lidar_sweeps:
        assert 15_000 <= len(points) <= 40_000
        rng = np.linalg.norm(points[:, :3], axis=1)
        assert rng.min() >= 0.95 and rng.max() <= 70.1
        assert set(np.unique(points[:, 4]).astype(int)) <= set(range(32)) and len(np.unique(points[:, 4])) >= 20
        assert points[:, 3].min() >= 0 and points[:, 3].max() <= 255 and np.all(points[:, 3] == np.rint(points[:, 3]))
        elevation = np.degrees(np.arcsin(points[:, 2] / rng))
        assert -33 < elevation.min() < -28 and elevation.max() < 13


def test_num_lidar_pts_counts_the_points_inside_each_box(lidar_sweeps):
    exact_global = exact_lidar = close_lidar = total = 0
    for points, lidar2global, anns, _ in lidar_sweeps:
        if not anns:
            continue
        stored = np.array([a["num_lidar_pts"] for a in anns])
        boxes_g = global_boxes(anns)
        # GLOBAL frame, where the boxes are exact (yaw-only): the counts must agree.
        exact_global += int((count_points_in_boxes(transform_points(points, lidar2global), boxes_g) == stored).sum())
        # LIDAR frame, box convention (centre transformed, yaw + heading of the rotation), as adapters do;
        # the lidar and ego tilt (~1-2 degrees, as in nuScenes) moves a few points across box faces.
        g2l = invert_pose(lidar2global)
        boxes_l = boxes_g.copy()
        boxes_l[:, :3] = transform_points(boxes_g[:, :3], g2l)
        boxes_l[:, 6] = normalize_yaw(boxes_g[:, 6] + np.arctan2(g2l[1, 0], g2l[0, 0]))
        in_lidar = count_points_in_boxes(points, boxes_l)
        exact_lidar += int((in_lidar == stored).sum())
        close_lidar += int((np.abs(in_lidar - stored) <= np.maximum(3, 0.1 * stored)).sum())
        total += len(anns)
    assert total > 40
    assert exact_global >= 0.99 * total
    assert exact_lidar >= 0.7 * total and close_lidar >= 0.93 * total


def test_every_point_lies_on_an_object_or_on_the_ground(lidar_sweeps):
    grounds = {index: layout.ground for index, layout, _ in iter_scenes(FRAMES, SCENES, SEED)}
    for points, lidar2global, anns, scene in lidar_sweeps:
        xyz = transform_points(points, lidar2global)
        on_object = points_in_boxes(xyz, global_boxes(anns), margin=0.02).any(axis=0)
        height = xyz[:, 2] - grounds[scene].height(xyz[:, :2])
        assert np.all(on_object | (np.abs(height) < 0.05)), "points float above the ground outside every box"
        assert on_object.sum() > 200 and np.abs(height[~on_object]).max() < 0.05


def test_boxes_never_overlap_in_bev(tables):
    by_sample: dict[str, list[dict]] = {}
    for a in tables["sample_annotation"]:
        by_sample.setdefault(a["sample_token"], []).append(a)
    for anns in by_sample.values():
        area = bev_overlap_area(global_boxes(anns), global_boxes(anns))
        np.fill_diagonal(area, 0.0)
        assert area.max() == 0.0


def test_simulated_traffic_never_overlaps_itself_or_the_ego():
    for seed in range(4):
        layout = sample_scene(np.random.default_rng(seed), 30)
        moved = False
        for state in simulate(layout):
            boxes = np.vstack([state.boxes, ego_box(state.ego2global)])
            boxes[:, 3:5] += GAP - 1e-6
            area = bev_overlap_area(boxes, boxes)
            np.fill_diagonal(area, 0.0)
            assert area.max() == 0.0, f"seed {seed} frame {state.index}"
            moved |= bool(state.moving.any())
        assert moved


def test_layout_sampler_follows_nuscenes_class_frequencies():
    counts: Counter = Counter()
    per_frame = []
    for seed in range(40):
        layout = sample_scene(np.random.default_rng(1000 + seed), 6)
        counts.update(CLASSES[c] for c in layout.actors.cls)
        per_frame += [int(s.annotated.sum()) for s in simulate(layout)]
    rare = ("trailer", "bus", "construction_vehicle", "motorcycle", "bicycle")
    order = [counts[c] for c in ("car", "pedestrian", "barrier", "traffic_cone", "truck")]
    assert order == sorted(order, reverse=True) and order[-1] > max(counts[c] for c in rare)
    assert all(counts[c] > 0 for c in CLASSES) and counts["bus"] < counts["car"] / 10
    assert 15 <= np.mean(per_frame) <= 40


def test_sampled_sizes_follow_the_class_means():
    layout_sizes: dict[str, list[np.ndarray]] = {}
    for seed in range(15):
        a = sample_scene(np.random.default_rng(2000 + seed), 4).actors
        for c, size in zip(a.cls, a.size):
            layout_sizes.setdefault(CLASSES[c], []).append(size)
    means = {"car": (4.6, 1.9, 1.7), "pedestrian": (0.7, 0.7, 1.75), "truck": (7.0, 2.5, 3.0), "barrier": (0.5, 2.5, 1.0),
             "traffic_cone": (0.4, 0.4, 1.0)}
    for name, mean in means.items():
        np.testing.assert_allclose(np.mean(layout_sizes[name], axis=0), mean, rtol=0.08, err_msg=name)


# ----------------------------------------------------------------------------------- cameras


def test_images_decode_at_the_requested_size_and_show_a_scene(dataset, tables):
    for sd in tables["sample_data"]:
        if sd["fileformat"] != "jpg":
            continue
        img = cv2.imread(str(dataset / sd["filename"]))
        assert img.shape == (HEIGHT, WIDTH, 3)
        sky, ground = img[: HEIGHT // 8].astype(float), img[-HEIGHT // 8:].astype(float)
        assert sky[..., 0].mean() > ground[..., 0].mean()  # bluish-bright sky over darker ground


def test_rendered_objects_fall_inside_their_projected_boxes():
    _, layout, rngs = next(iter_scenes(FRAMES, SCENES, SEED))
    rig = make_rig(WIDTH, HEIGHT)
    assets = SceneAssets(layout)
    state = simulate(layout)[0]
    _, _, parts, part_ids = lidar_frame(layout, assets, state, rig, rngs[0])
    lit = CameraRenderer.lit_ground(layout)
    plane = layout.ground.plane_near(state.ego2global[:2, 3])
    seen = 0
    for k, cam in enumerate(rig.cameras):
        cam2global = state.ego2global @ cam.cam2ego
        out = CameraRenderer(cam, seed=k).render(layout, assets, lit, cam2global, plane, parts, part_ids,
                                                 state.boxes[state.annotated], len(layout.actors))
        rects, valid = box_to_image_rect(state.boxes, cam.K, invert_pose(cam2global), WIDTH, HEIGHT)
        for actor in np.unique(out.ids[out.ids >= 0]):
            assert valid[actor]
            v, u = np.nonzero(out.ids == actor)
            x1, y1, x2, y2 = rects[actor]
            assert u.min() >= x1 - 1 and u.max() <= x2 + 1 and v.min() >= y1 - 1 and v.max() <= y2 + 1
            seen += 1
        assert np.all(out.visible <= out.silhouette)
    assert seen >= 5


# ---------------------------------------------------------------------------- nuScenes adapter


def test_nuscenes_adapter_reads_the_dataset(dataset, tables):
    adapter = NuScenesAdapter(dataset, VERSION)
    frames = [adapter.load(f) for f in adapter.list_frames()]
    assert len(frames) == FRAMES
    centres_seen = centres_total = 0
    for frame in frames:
        assert [c.name for c in frame.cameras] == ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                                                   "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
        assert all((c.width, c.height) == (WIDTH, HEIGHT) for c in frame.cameras)
        points = frame.points()
        assert points.shape[1] == 5 and len(frame.gt) > 5
        assert set(frame.gt.classes) <= set(CLASSES)
        # every GT centre with LiDAR returns projects into one of the six images (360 degree rig)
        for centre in frame.gt.boxes[frame.gt.num_points > 0, :3]:
            if np.hypot(*centre[:2]) < 3.0:
                continue
            centres_total += 1
            centres_seen += any(in_image(*project_points(centre[None], c.K, c.lidar2cam), c.width, c.height)[0]
                                for c in frame.cameras)
        # boxes stand on the ground: LiDAR z of the box bottom is about -1.84 m (mount height)
        bottom = frame.gt.boxes[:, 2] - frame.gt.boxes[:, 5] / 2
        assert np.median(np.abs(bottom[np.hypot(*frame.gt.boxes[:, :2].T) < 30] + 1.84)) < 0.5
    assert centres_total > 20 and centres_seen == centres_total
    # moving tracks carry their speed; the ids are the annotation tokens
    speeds = np.concatenate([np.hypot(*f.gt.velocity.T) for f in frames])
    assert np.nanmax(speeds) > 1.0 and np.isfinite(speeds).mean() > 0.8
    ids = np.concatenate([f.gt.ids for f in frames])
    assert set(ids) == {a["token"] for a in tables["sample_annotation"]}
    attribute = {r["token"]: r["name"] for r in tables["attribute"]}
    of_ann = {a["token"]: attribute[a["attribute_tokens"][0]] if a["attribute_tokens"] else None
              for a in tables["sample_annotation"]}
    names = np.array([of_ann[i] for i in ids], dtype=object)
    known = np.isfinite(speeds)
    assert np.all(speeds[known & (names == "vehicle.parked")] < 1e-6)
    assert np.all(speeds[known & np.isin(names, ["vehicle.moving", "pedestrian.moving"])] > 0.3)
    # the frames carry the generator's attributes ('' for barriers and cones, as the devkit reads them)
    attrs = np.concatenate([f.gt.attributes for f in frames])
    assert attrs.tolist() == [n or "" for n in names] and len(set(attrs)) >= 5
