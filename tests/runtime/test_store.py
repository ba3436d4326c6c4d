"""Atomic shards, footer checks, foreign/corrupt files, inspect output."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from labelfactory.errors import SchemaError
from labelfactory.schemas import DETECTIONS_2D
from labelfactory.store.atomic import atomic_path
from labelfactory.store.inspect import describe
from labelfactory.store.shards import footer_rows, read_shard, read_stage, write_shard


def _dets(n: int) -> pa.Table:
    return pa.Table.from_pylist(
        [
            {"det_id": f"f:CAM:{i}", "frame_id": "f", "camera": "CAM", "x1": 1.0, "y1": 2.0, "x2": 3.0, "y2": 4.0,
             "class_name": "car", "score": 0.5, "detector": "test", "detector_version": "0"}
            for i in range(n)
        ],
        schema=DETECTIONS_2D,
    )


def test_write_read_roundtrip_keeps_field_metadata(tmp_path):
    path = tmp_path / "stage" / "part-00000.parquet"
    rows, sha = write_shard(_dets(3), path, DETECTIONS_2D, {"labelfactory.stage": "detect2d"})
    assert rows == 3 and len(sha) == 64
    tbl = read_shard(path, DETECTIONS_2D, stage="detect2d")
    assert tbl.num_rows == 3
    assert tbl.schema.field("x1").metadata[b"unit"] == b"px"
    assert not list(path.parent.glob(".*")), "no temp files may remain"


def test_atomic_path_leaves_nothing_on_error(tmp_path):
    final = tmp_path / "x.parquet"
    with pytest.raises(RuntimeError):
        with atomic_path(final) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("crash")
    assert not final.exists() and not list(tmp_path.iterdir())


def test_missing_columns_are_refused(tmp_path):
    with pytest.raises(SchemaError, match="missing"):
        write_shard(_dets(1).drop(["score"]), tmp_path / "p.parquet", DETECTIONS_2D, {})


def test_foreign_and_corrupt_files_name_the_file(tmp_path):
    foreign = tmp_path / "foreign.parquet"
    pq.write_table(pa.table({"a": [1]}), foreign)
    with pytest.raises(SchemaError, match="expected 'detect2d'") as exc:
        read_shard(foreign, DETECTIONS_2D, stage="detect2d")
    assert str(foreign) in str(exc.value)
    corrupt = tmp_path / "corrupt.parquet"
    corrupt.write_bytes(b"PAR1 not really")
    with pytest.raises(SchemaError, match="not a readable Parquet"):
        footer_rows(corrupt)


def test_wrong_stage_columns_reported(tmp_path):
    path = tmp_path / "p.parquet"
    write_shard(_dets(1), path, DETECTIONS_2D, {"labelfactory.stage": "gbs"})
    from labelfactory.schemas import PROPOSALS

    with pytest.raises(SchemaError, match="lacks columns"):
        read_shard(path, PROPOSALS)


def test_read_stage_and_inspect(tmp_path):
    d = tmp_path / "detect2d"
    write_shard(_dets(2), d / "part-00000.parquet", DETECTIONS_2D, {"labelfactory.stage": "detect2d"})
    write_shard(_dets(3), d / "part-00001.parquet", DETECTIONS_2D, {"labelfactory.stage": "detect2d"})
    (d / "_manifest").mkdir()
    assert read_stage(d).num_rows == 5
    text = describe(d, rows=2)
    assert "shards: 2" in text and "rows: 5" in text and "labelfactory.stage: detect2d" in text
    assert "x1: float" in text and "[px]" in text
