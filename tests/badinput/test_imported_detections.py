"""Imported 2D detections (``detect2d.backend = "file"``, Parquet) that are not what they claim:
another stage's shard, a missing column, unreadable bytes, empty or inverted boxes, unknown class
names. ``labelfactory run`` exits 1 naming the file and the fix, and detect2d (and everything
after it) writes nothing, in both ``--on-error`` modes (the file is read once per shard, so no
frame can be skipped around it)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from tests.distributed.pipeline import MAP_STAGES, SLOW_STAGE, invoke, set_args


@pytest.fixture(scope="module")
def clean_run(small_dataset, tmp_path_factory) -> Path:
    from tests.distributed.pipeline import run_serial

    run_dir = tmp_path_factory.mktemp("import-source") / "run"
    run_serial(run_dir, small_dataset, shard_size=2, until="detect2d")
    return run_dir


def _detections(clean_run: Path) -> pa.Table:
    return pq.read_table(clean_run / "detect2d" / "part-00000.parquet")


def _write(table: pa.Table, path: Path) -> Path:
    pq.write_table(table, path)
    return path


def _another_stage(clean_run, out):
    src = clean_run / "ingest" / "part-00000.parquet"
    return shutil.copyfile(src, out / "detections.parquet"), "lack columns", "detections_2d schema"


def _missing_column(clean_run, out):
    return _write(_detections(clean_run).drop_columns(["score"]), out / "no_score.parquet"), "lack columns ['score']", "schema"


def _not_parquet(clean_run, out):
    path = out / "truncated.parquet"
    data = (clean_run / "detect2d" / "part-00000.parquet").read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path, "not a readable Parquet", "detect2d.file.path"


def _with_box(x1_offset: float):
    def damage(clean_run, out):
        t = _detections(clean_run)
        x1 = t["x1"].to_pylist()
        x2 = t["x2"].to_pylist()
        x2[0] = x1[0] + x1_offset
        t = t.set_column(t.schema.get_field_index("x2"), "x2", pa.array(x2, t.schema.field("x2").type))
        return _write(t, out / "boxes.parquet"), "invalid boxes", "fix or drop those rows"

    return damage


def _unknown_class(clean_run, out):
    t = _detections(clean_run)
    names = t["class_name"].to_pylist()
    names[0] = "hovercraft"
    t = t.set_column(t.schema.get_field_index("class_name"), "class_name", pa.array(names, pa.string()))
    return _write(t, out / "classes.parquet"), "hovercraft", "class_map"


CASES = {
    "parquet-from-another-stage": _another_stage,
    "missing-column": _missing_column,
    "truncated-parquet": _not_parquet,
    "zero-width-box": _with_box(0.0),
    "negative-width-box": _with_box(-3.0),
    "unknown-class-name": _unknown_class,
}


def _file_backend(path: Path) -> list[str]:
    return ["--set", 'detect2d.backend="file"', "--set", 'detect2d.file.format="parquet"',
            "--set", f'detect2d.file.path="{path}"']


def test_the_clean_export_imports(clean_run, small_dataset, tmp_path):
    """Positive control: the same import path with intact detections runs through."""
    result = invoke("run", *set_args(tmp_path / "run", small_dataset, 2), *_file_backend(clean_run / "detect2d"),
                    "--until", SLOW_STAGE)
    assert result.exit_code == 0, result.output
    columns = ["frame_id", "camera", "x1", "y1", "x2", "y2", "class_name", "score"]
    got = pq.read_table(tmp_path / "run" / "detect2d").select(columns)
    ref = pq.read_table(clean_run / "detect2d").select(columns)
    assert got.to_pylist() == ref.to_pylist()


@pytest.mark.parametrize("mode", ["fail", "skip"])
@pytest.mark.parametrize("case", list(CASES))
def test_bad_detection_file_is_refused(case, mode, clean_run, small_dataset, tmp_path):
    path, what, fix = CASES[case](clean_run, tmp_path)
    run_dir = tmp_path / "run"
    result = invoke("run", *set_args(run_dir, small_dataset, 2), *_file_backend(path), "--on-error", mode)
    assert result.exit_code == 1, result.output
    assert what in result.output and fix in result.output, result.output
    assert "Traceback" not in result.output
    for stage in MAP_STAGES[1:]:
        assert not list((run_dir / stage).glob("part-*.parquet")), f"{stage} wrote shards from a bad import"
    fails = pq.read_table(run_dir / "_failures.parquet")
    assert set(fails["stage"].to_pylist()) == {"detect2d"}
    assert all(what in m for m in fails["message"].to_pylist())
    assert pc.all(pc.equal(fails["frame_id"], "")).as_py(), "a file-level error belongs to no frame"


@pytest.mark.parametrize("case", [c for c in CASES if c != "truncated-parquet"])  # pyarrow's text names that one
def test_the_refusal_names_the_file(case, clean_run, small_dataset, tmp_path):
    path, _, _ = CASES[case](clean_run, tmp_path)
    run_dir = tmp_path / "run"
    result = invoke("run", *set_args(run_dir, small_dataset, 2), *_file_backend(path))
    assert result.exit_code == 1
    assert str(path) in result.output
    assert all(str(path) in m for m in pq.read_table(run_dir / "_failures.parquet")["message"].to_pylist())
