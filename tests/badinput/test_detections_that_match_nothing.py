"""Imported detections that would silently change or vanish: COCO categories (or images) sharing
an id, a detections file of another dataset (it matches none, or too few, of the run's frames),
camera names that differ from the dataset's only in case. Each is an error naming the file and
what matched; the clean import still runs (``test_imported_detections``)."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from tests.distributed.pipeline import invoke, set_args


@pytest.fixture(scope="module")
def clean_run(small_dataset, tmp_path_factory) -> Path:
    from tests.distributed.pipeline import run_serial

    run_dir = tmp_path_factory.mktemp("match-source") / "run"
    run_serial(run_dir, small_dataset, shard_size=2, until="detect2d")
    return run_dir


def _parquet_run(path: Path, small_dataset: Path, tmp_path: Path, *extra: str):
    return invoke("run", *set_args(tmp_path / "run", small_dataset, 2), "--set", 'detect2d.backend="file"',
                  "--set", f'detect2d.file.path="{path}"', *extra, "--until", "detect2d")


def _with_column(table: pa.Table, name: str, values: list) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, pa.array(values, table.schema.field(name).type))


def test_a_parquet_file_of_another_dataset_is_refused(clean_run, small_dataset, tmp_path):
    """Every frame id renamed (another dataset's export): 0 of 4 frames match; before, exit 0 with 0 detections."""
    t = pq.read_table(clean_run / "detect2d")
    t = _with_column(t, "frame_id", ["other-" + f for f in t["frame_id"].to_pylist()])
    path = tmp_path / "other.parquet"
    pq.write_table(t, path)
    result = _parquet_run(path, small_dataset, tmp_path)
    assert result.exit_code == 1, result.output
    assert "matches 0 of the run's 4 frames" in result.output and str(path) in result.output
    assert "other-" in result.output and "min_frame_fraction" in result.output


@pytest.mark.parametrize("fraction, code", [(None, 1), ("0.2", 0)])
def test_a_file_covering_too_few_frames_is_refused_unless_allowed(fraction, code, clean_run, small_dataset, tmp_path):
    """One of four frames (25 %) is under the default 50 %; ``min_frame_fraction = 0.2`` accepts it."""
    t = pq.read_table(clean_run / "detect2d")
    first = t["frame_id"][0].as_py()
    path = tmp_path / "one.parquet"
    pq.write_table(t.filter(pc.equal(t["frame_id"], first)), path)
    extra = ("--set", f"detect2d.file.min_frame_fraction={fraction}") if fraction else ()
    result = _parquet_run(path, small_dataset, tmp_path, *extra)
    assert result.exit_code == code, result.output
    if code:
        assert f"matches 1 of the run's 4 frames ({first})" in result.output


def test_lower_cased_camera_names_are_an_error(clean_run, small_dataset, tmp_path):
    """``cam_front`` for ``CAM_FRONT``: before, every detection was ignored and the run exited 0."""
    t = pq.read_table(clean_run / "detect2d")
    t = _with_column(t, "camera", [c.lower() for c in t["camera"].to_pylist()])
    path = tmp_path / "lower.parquet"
    pq.write_table(t, path)
    result = _parquet_run(path, small_dataset, tmp_path)
    assert result.exit_code == 1, result.output
    assert "only in case" in result.output and "cam_" in result.output and str(path) in result.output


def _coco(tmp_path: Path, images: list[dict], categories: list[dict], annotations: list[dict]) -> tuple[str, str]:
    coco = tmp_path / "dets.json"
    coco.write_text(json.dumps({"images": images, "categories": categories, "annotations": annotations}))
    image_map = tmp_path / "map.json"
    image_map.write_text(json.dumps({"a.jpg": {"frame_id": "f0", "camera": "CAM_FRONT"},
                                     "b.jpg": {"frame_id": "f1", "camera": "CAM_FRONT"}}))
    return str(coco), str(image_map)


@pytest.mark.parametrize("what", ["category", "image"])
def test_coco_ids_listed_twice_are_an_error(what, tmp_path):
    """Two categories sharing id 1 (car, bicycle): before, every car became a bicycle; two images
    sharing an id: before, the detections of one were filed under the other."""
    from labelfactory.detectors.file import FileConfig, load_index
    from labelfactory.errors import SchemaError

    images = [{"id": 1, "file_name": "a.jpg"}, {"id": 1 if what == "image" else 2, "file_name": "b.jpg"}]
    categories = [{"id": 1, "name": "car"}, {"id": 1 if what == "category" else 2, "name": "bicycle"}]
    path, image_map = _coco(tmp_path, images, categories,
                            [{"image_id": 1, "category_id": 1, "bbox": [1, 2, 30, 40], "score": 0.9}])
    with pytest.raises(SchemaError) as err:
        load_index(FileConfig(path=path, format="coco", image_map=image_map))
    expected = "'car' and 'bicycle'" if what == "category" else "'a.jpg' and 'b.jpg'"
    assert f"COCO {what} id 1 is listed twice ({expected})" in err.value.message
    assert err.value.where == path and f"give every {what} its own id" in err.value.fix


def test_distinct_coco_ids_still_load(tmp_path):
    from labelfactory.detectors.file import FileConfig, load_index

    path, image_map = _coco(tmp_path, [{"id": 1, "file_name": "a.jpg"}, {"id": 2, "file_name": "b.jpg"}],
                            [{"id": 1, "name": "car"}, {"id": 2, "name": "bicycle"}],
                            [{"image_id": 1, "category_id": 1, "bbox": [1, 2, 30, 40], "score": 0.9},
                             {"image_id": 2, "category_id": 2, "bbox": [1, 2, 30, 40], "score": 0.8}])
    index = load_index(FileConfig(path=path, format="coco", image_map=image_map))
    assert {f: [str(c) for c in d["CAM_FRONT"].class_names] for f, d in index.groups.items()} == \
        {"f0": ["car"], "f1": ["bicycle"]}
