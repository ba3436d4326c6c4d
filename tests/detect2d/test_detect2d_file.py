"""File backend: COCO JSON + image map, Parquet, SAM3 per-camera metadata (real detector output)."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from labelfactory.detectors.file import FileConfig, load_index
from labelfactory.errors import ConfigError, DataError, SchemaError, UnknownClassError
from labelfactory.stages.detect2d import Detect2DConfig, detector_metadata
from tests.detect2d.helpers import assert_valid_detections, boxes_of, camera, detect, frame

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
SAM3 = FIXTURES / "sam3"
NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
TOKEN = "ca9a282c9e77460f8360f564131a8af5"  # the nuScenes sample of the SAM3 fixture


def file_cfg(**file_kw) -> Detect2DConfig:
    return Detect2DConfig(backend="file", min_score=0.0, nms_iou=1.0, file=FileConfig(**file_kw))


def write_json(path: Path, obj) -> str:
    path.write_text(json.dumps(obj))
    return str(path)


# ------------------------------------------------------------------------------------------ COCO


def coco_file(tmp_path: Path) -> tuple[str, str]:
    coco = {
        "images": [{"id": 1, "file_name": "samples/CAM_FRONT/a.jpg"}, {"id": 2, "file_name": "b.jpg"},
                   {"id": 3, "file_name": "stray.jpg"}, {"id": 4, "file_name": "c.jpg"}],
        "categories": [{"id": 1, "name": "car"}, {"id": 2, "name": "person"}, {"id": 3, "name": "traffic cone"},
                       {"id": 4, "name": "traffic light"}],
        "annotations": [
            {"image_id": 1, "category_id": 1, "bbox": [10, 20, 100, 50], "score": 0.9},
            {"image_id": 1, "category_id": 2, "bbox": [300, 100, 20, 60], "score": 0.7},
            {"image_id": 1, "category_id": 4, "bbox": [500, 10, 10, 30], "score": 0.8},
            {"image_id": 2, "category_id": 3, "bbox": [700, 400, 30, 40], "score": 0.4},
            {"image_id": 3, "category_id": 1, "bbox": [0, 0, 10, 10], "score": 0.5},
        ],
    }
    image_map = {"a.jpg": {"frame_id": "f0", "camera": "CAM_FRONT"},
                 "b.jpg": {"frame_id": "f0", "camera": "CAM_LEFT"},
                 "c.jpg": {"frame_id": "f1", "camera": "CAM_FRONT"}}
    return write_json(tmp_path / "dets.json", coco), write_json(tmp_path / "map.json", image_map)


def two_cams(frame_id="f0"):
    return frame(cameras=(camera("CAM_FRONT"), camera("CAM_LEFT", np.pi / 2)), frame_id=frame_id)


def test_coco_results_are_mapped_to_frames_and_cameras(tmp_path, caplog):
    path, image_map = coco_file(tmp_path)
    cfg = file_cfg(path=path, format="coco", image_map=image_map,
                   class_map={"person": "pedestrian", "traffic light": ""})
    with caplog.at_level(logging.WARNING):
        fr = two_cams()
        table = detect(fr, cfg)
    assert_valid_detections(table, fr)
    rows = sorted(zip(table.column("camera").to_pylist(), table.column("class_name").to_pylist(),
                      map(tuple, boxes_of(table).tolist())))
    assert rows == [("CAM_FRONT", "car", (10, 20, 110, 70)), ("CAM_FRONT", "pedestrian", (300, 100, 320, 160)),
                    ("CAM_LEFT", "traffic_cone", (700, 400, 730, 440))]
    assert table.column("detector").to_pylist() == ["file:coco"] * 3
    assert "stray.jpg" in caplog.text and "1 images match no frame" in caplog.text
    meta = detector_metadata(cfg)
    assert meta["unmatched_images"] == "1" and meta["simulated"] == "false" and meta["detections_total"] == "3"
    # image 4 is listed without detections: frame f1 is covered and reads as empty
    assert detect(frame(cameras=(camera("CAM_FRONT"),), frame_id="f1"), cfg).num_rows == 0


def test_coco_bare_results_list(tmp_path):
    results = [{"file_name": "a.jpg", "category_name": "truck", "bbox": [1, 2, 3, 4], "score": 0.5}]
    image_map = write_json(tmp_path / "map.json", {"a.jpg": {"frame_id": "f0", "camera": "CAM_FRONT"}})
    table = detect(frame(), file_cfg(path=write_json(tmp_path / "r.json", results), format="coco", image_map=image_map))
    assert table.column("class_name").to_pylist() == ["truck"]
    np.testing.assert_allclose(boxes_of(table), [[1, 2, 4, 6]])


def test_coco_frame_not_in_file_raises(tmp_path):
    path, image_map = coco_file(tmp_path)
    cfg = file_cfg(path=path, format="coco", image_map=image_map, class_map={"person": "pedestrian", "traffic light": ""})
    with pytest.raises(DataError, match="have no image in the detections file"):
        detect(two_cams("f9"), cfg)
    with pytest.raises(DataError, match=r"cameras \['CAM_LEFT'\]"):  # f1 covers only CAM_FRONT
        detect(two_cams("f1"), cfg)


def test_coco_unknown_category_names_the_file(tmp_path):
    path, image_map = coco_file(tmp_path)
    with pytest.raises(UnknownClassError, match="'person'") as err:
        load_index(FileConfig(path=path, format="coco", image_map=image_map))
    assert "dets.json" in str(err.value) and "class_map" in str(err.value)


@pytest.mark.parametrize(
    "content, error, match",
    [
        ("{not json", SchemaError, "not valid JSON"),
        ('{"images": []}', SchemaError, "no 'annotations'"),
        ('[{"file_name": "a.jpg", "category_name": "car", "bbox": [1, 2, -3, 4], "score": 0.5}]', DataError, "x2 > x1"),
        ('[{"file_name": "a.jpg", "category_name": "car", "bbox": [1, 2, 3, 4], "score": 1.5}]', DataError, "not in"),
        ('[{"file_name": "a.jpg", "category_name": "car", "bbox": [1, 2, 3], "score": 0.5}]', SchemaError, "x, y, w, h"),
        ('[{"image_id": 7, "category_id": 1, "bbox": [1, 2, 3, 4], "score": 0.5}]', SchemaError, "images"),
    ],
)
def test_malformed_coco_raises_naming_the_file(tmp_path, content, error, match):
    (tmp_path / "bad.json").write_text(content)
    image_map = write_json(tmp_path / "map.json", {"a.jpg": {"frame_id": "f0", "camera": "CAM_FRONT"}})
    with pytest.raises(error, match=match) as err:
        load_index(FileConfig(path=str(tmp_path / "bad.json"), format="coco", image_map=image_map))
    assert "bad.json" in str(err.value)


def test_coco_needs_an_image_map(tmp_path):
    path, _ = coco_file(tmp_path)
    with pytest.raises(ConfigError, match="detect2d.file.image_map"):
        load_index(FileConfig(path=path, format="coco"))


def test_malformed_image_map(tmp_path):
    path, _ = coco_file(tmp_path)
    bad = write_json(tmp_path / "map.json", {"a.jpg": {"frame": "f0"}})
    with pytest.raises(SchemaError, match="frame_id") as err:
        load_index(FileConfig(path=path, format="coco", image_map=bad))
    assert "map.json" in str(err.value)


def test_boxes_outside_the_image_raise(tmp_path):
    results = [{"file_name": "a.jpg", "category_name": "car", "bbox": [900, 10, 30, 30], "score": 0.5}]
    image_map = write_json(tmp_path / "map.json", {"a.jpg": {"frame_id": "f0", "camera": "CAM_FRONT"}})
    cfg = file_cfg(path=write_json(tmp_path / "r.json", results), format="coco", image_map=image_map)
    with pytest.raises(DataError, match="entirely outside"):
        detect(frame(), cfg)  # 800x450 image


# --------------------------------------------------------------------------------------- Parquet


def test_parquet_round_trip_of_stage_output(tmp_path):
    fr = frame([[12.0, 0.0, 0.0, 4.5, 1.8, 1.5, 0.2], [20.0, 4.0, 0.0, 4.5, 1.8, 1.5, 0.0]], ["car", "bus"],
               frame_id="f0")
    original = detect(fr, Detect2DConfig(backend="simulated", min_score=0.0))
    pq.write_table(original, tmp_path / "part-00000.parquet")
    cfg = Detect2DConfig(backend="file", min_score=0.0, file=FileConfig(path=str(tmp_path), format="parquet"))
    imported = detect(fr, cfg)
    assert imported.equals(original)  # same rows, ids, and the original detector name/version
    meta = detector_metadata(cfg)
    assert meta["detector"] == "simulated" and meta["simulated"] == "true"


def test_parquet_missing_columns_and_garbage(tmp_path):
    import pyarrow as pa

    pq.write_table(pa.table({"frame_id": ["f0"], "camera": ["CAM_FRONT"], "x1": [1.0]}), tmp_path / "a.parquet")
    with pytest.raises(SchemaError, match=r"lack columns \['y1', 'x2', 'y2', 'class_name', 'score'\]") as err:
        load_index(FileConfig(path=str(tmp_path / "a.parquet"), format="parquet"))
    assert "a.parquet" in str(err.value)
    (tmp_path / "b.parquet").write_bytes(b"this is not parquet")
    with pytest.raises(SchemaError, match="not a readable Parquet") as err:
        load_index(FileConfig(path=str(tmp_path / "b.parquet"), format="parquet"))
    assert "b.parquet" in str(err.value)


# ------------------------------------------------------------------------------------------ SAM3


def sam3_frame(frame_id=TOKEN):
    return frame(cameras=tuple(camera(c, width=1600, height=900, focal=1260.0) for c in NUSCENES_CAMERAS),
                 frame_id=frame_id)


def sam3_counts() -> dict[str, int]:
    return {f.stem: len(json.loads(f.read_text())["instances"]) for f in sorted((SAM3 / "metadata").glob("*.json"))}


def test_sam3_single_frame_folder_with_image_map(tmp_path):
    image_map = write_json(tmp_path / "map.json", {f"{c}.json": {"frame_id": TOKEN, "camera": c} for c in NUSCENES_CAMERAS})
    cfg = file_cfg(path=str(SAM3), format="sam3", image_map=image_map)
    fr = sam3_frame()
    table = detect(fr, cfg)
    assert_valid_detections(table, fr)
    counts = sam3_counts()
    assert table.num_rows == sum(counts.values()) == 71
    got = {c: table.column("camera").to_pylist().count(c) for c in NUSCENES_CAMERAS}
    assert got == counts
    assert table.column("detector").to_pylist()[0] == "file:sam3"
    first = json.loads((SAM3 / "metadata" / "CAM_BACK_LEFT.json").read_text())["instances"][0]
    back_left = table.filter(np.array(table.column("camera").to_pylist()) == "CAM_BACK_LEFT")
    assert any(np.allclose(b, first["bbox"], atol=1e-3) for b in boxes_of(back_left))


def test_sam3_nms_removes_duplicates_only_within_camera_and_class(tmp_path):
    image_map = write_json(tmp_path / "map.json", {f"{c}.json": {"frame_id": TOKEN, "camera": c} for c in NUSCENES_CAMERAS})
    table = detect(sam3_frame(), Detect2DConfig(backend="file", min_score=0.0, nms_iou=0.3,
                                               file=FileConfig(path=str(SAM3), format="sam3", image_map=image_map)))
    from tests.detect2d.helpers import max_same_group_iou

    assert 0 < table.num_rows <= 71 and max_same_group_iou(table) <= 0.3


def test_sam3_per_frame_layout_needs_no_map(tmp_path):
    shutil.copytree(SAM3 / "metadata", tmp_path / "root" / TOKEN / "metadata")
    shutil.copy(SAM3 / "class_mapping.json", tmp_path / "root" / "class_mapping.json")
    table = detect(sam3_frame(), file_cfg(path=str(tmp_path / "root"), format="sam3"))
    assert table.num_rows == 71


def test_sam3_unmatched_files_are_reported_and_uncovered_cameras_fail(tmp_path, caplog):
    image_map = write_json(tmp_path / "map.json",
                           {f"{c}.json": {"frame_id": TOKEN, "camera": c} for c in NUSCENES_CAMERAS if c != "CAM_BACK"})
    cfg = file_cfg(path=str(SAM3), format="sam3", image_map=image_map)
    with caplog.at_level(logging.WARNING):
        meta = detector_metadata(cfg)
    assert meta["unmatched_images"] == "1" and "CAM_BACK.json" in caplog.text
    with pytest.raises(DataError, match=r"\['CAM_BACK'\]"):
        detect(sam3_frame(), cfg)
    fr = frame(cameras=tuple(camera(c, width=1600, height=900) for c in NUSCENES_CAMERAS if c != "CAM_BACK"),
               frame_id=TOKEN)
    assert detect(fr, cfg).num_rows == 71 - sam3_counts()["CAM_BACK"]


def test_sam3_single_folder_without_map_is_a_config_error():
    with pytest.raises(ConfigError, match="does not name its frame"):
        load_index(FileConfig(path=str(SAM3), format="sam3"))


def test_malformed_sam3_names_the_file(tmp_path):
    root = tmp_path / "sam3"
    shutil.copytree(SAM3, root)
    bad = root / "metadata" / "CAM_FRONT.json"
    data = json.loads(bad.read_text())
    del data["instances"][3]["bbox"]
    bad.write_text(json.dumps(data))
    image_map = write_json(tmp_path / "map.json", {f"{c}.json": {"frame_id": TOKEN, "camera": c} for c in NUSCENES_CAMERAS})
    with pytest.raises(SchemaError, match="instance #3") as err:
        load_index(FileConfig(path=str(root), format="sam3", image_map=image_map))
    assert "CAM_FRONT.json" in str(err.value)
    data["instances"][3]["bbox"] = [1, 2, 3, 4]
    data["instances"][3]["class_id"] = 0  # says car
    data["instances"][3]["class_name"] = "truck"
    bad.write_text(json.dumps(data))
    with pytest.raises(DataError, match="disagrees with class_id"):
        load_index(FileConfig(path=str(root), format="sam3", image_map=image_map))


def test_index_is_reread_when_the_file_changes(tmp_path):
    image_map = write_json(tmp_path / "map.json", {"a.jpg": {"frame_id": "f0", "camera": "CAM_FRONT"}})
    path = tmp_path / "r.json"
    write_json(path, [{"file_name": "a.jpg", "category_name": "car", "bbox": [1, 2, 3, 4], "score": 0.5}])
    cfg = FileConfig(path=str(path), format="coco", image_map=image_map)
    first = load_index(cfg)
    write_json(path, [{"file_name": "a.jpg", "category_name": "car", "bbox": [1, 2, 3, 4], "score": 0.5}] * 2)
    second = load_index(cfg)
    assert (first.num_detections, second.num_detections) == (1, 2) and first.version != second.version


REAL_NUSCENES = FIXTURES / "real" / "nuscenes_demo"


@pytest.mark.skipif(not REAL_NUSCENES.is_dir(),
                    reason="tests/fixtures/real/nuscenes_demo (real nuScenes frame) not present")
def test_sam3_on_the_real_nuscenes_frame_lands_on_its_objects(tmp_path):
    """Real detector output on the real frame: imported boxes overlap the dataset's own 2D boxes
    (measured: 45 % of the 71 SAM3 boxes have IoU >= 0.5 with a cam_instances box, 39 % recall)."""
    from labelfactory.data.adapters import DatasetConfig, make_adapter
    from tests.detect2d.helpers import rect_iou, run_config

    dataset = DatasetConfig(kind="nuscenes-info", root=str(REAL_NUSCENES))
    adapter = make_adapter(dataset)
    (frame_id,) = adapter.list_frames()
    assert frame_id == TOKEN
    fr = adapter.load(frame_id)
    image_map = write_json(tmp_path / "map.json", {f"{c.name}.json": {"frame_id": frame_id, "camera": c.name}
                                                   for c in fr.cameras})
    config = run_config(dataset=dataset)
    sam3 = detect(fr, file_cfg(path=str(SAM3), format="sam3", image_map=image_map), config)
    gt2d = detect(fr, Detect2DConfig(backend="dataset"), config)
    assert_valid_detections(sam3, fr)
    hits = 0
    for cam in fr.cameras:
        mine = np.array(sam3.column("camera").to_pylist()) == cam.name
        theirs = np.array(gt2d.column("camera").to_pylist()) == cam.name
        if mine.any() and theirs.any():
            hits += int((rect_iou(boxes_of(sam3.filter(mine)), boxes_of(gt2d.filter(theirs))).max(axis=1) >= 0.5).sum())
    assert hits / sam3.num_rows > 0.35
