"""Malformed datasets through ``labelfactory run``, end to end.

For every kind of damage: the run exits 1 with one message that names the file (or record) and
says what to do, without a traceback; no stage writes a partial or wrong shard. With
``--on-error skip`` a per-frame problem instead fails only the frames it touches: they are listed
in ``_failures.parquet`` (downstream stages list them as ``UpstreamFailed``), every other frame's
rows equal a clean run's, and the exit code is 3. Dataset-level problems (unknown category,
duplicated or no frames, a missing table) stop the run with exit 1 in both modes.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from labelfactory.store.manifest import read_records
from labelfactory.store.shards import read_shard, read_stage
from tests.badinput.conftest import Dataset
from tests.distributed.cluster import process_env
from tests.distributed.pipeline import MAP_STAGES, SLOW_STAGE, STAGES, cli, invoke, map_stages_of, set_args, temp_leftovers


@dataclass
class Expect:
    """What a damage must produce: the frames it fails (empty: the whole dataset is refused) and
    fragments the message must contain (``where``: file names / record tokens; ``what``: the problem)."""

    frames: list[str]
    where: list[str]
    what: str
    stage: str = "ingest"


@dataclass(frozen=True)
class Case:
    """``known_bug``: mode ("fail", "skip") -> why the case fails today (a strict xfail)."""

    name: str
    damage: Callable[[Dataset], Expect]
    known_bug: dict[str, str] = field(default_factory=dict)


def _truncate_lidar(d: Dataset) -> Expect:
    path = d.lidar(1)
    path.write_bytes(path.read_bytes()[:-6])
    return Expect([d.frame_ids[1]], [path.name], "truncated")


def _empty_lidar(d: Dataset) -> Expect:
    d.lidar(1).write_bytes(b"")
    return Expect([d.frame_ids[1]], [d.lidar(1).name], "0 bytes")


def _points_with(value: float, column: int):
    def damage(d: Dataset) -> Expect:
        pts = d.points(2)
        pts[len(pts) // 2, column] = value
        pts.tofile(d.lidar(2))
        return Expect([d.frame_ids[2]], [d.lidar(2).name], "NaN/inf")

    return damage


def _missing_image(d: Dataset) -> Expect:
    d.image(2).unlink()
    return Expect([d.frame_ids[2]], [d.image(2).name], "image not found")


def _image_is_a_folder(d: Dataset) -> Expect:
    d.image(3).unlink()
    d.image(3).mkdir()
    return Expect([d.frame_ids[3]], [d.image(3).name], "image")


def _undecodable_image(d: Dataset) -> Expect:
    d.image(3).write_bytes(b"this is not a JPEG")
    return Expect([d.frame_ids[3]], [d.image(3).name], "image")


def _intrinsics(matrix) -> Callable[[Dataset], Expect]:
    def damage(d: Dataset) -> Expect:
        token, frames = d.camera_calibration(0)
        d.edit_calibration(token, camera_intrinsic=matrix)
        return Expect(frames, ["calibrated_sensor.json", "CAM_FRONT"], "3x3")

    return damage


def _pose(**fields) -> Callable[[Dataset], Expect]:
    def damage(d: Dataset) -> Expect:
        token, frames = d.camera_calibration(0)
        d.edit_calibration(token, **fields)
        return Expect(frames, [token], "bad pose")

    return damage


def _box(**fields) -> Callable[[Dataset], Expect]:
    def damage(d: Dataset) -> Expect:
        token = d.gt_token(3)
        d.edit_annotation(token, **fields)
        return Expect([d.frame_ids[3]], ["sample_annotation.json", token], "non-positive or non-finite")

    return damage


def _unknown_category(d: Dataset) -> Expect:
    records = d.records("category")
    records[0]["name"] = "vehicle.hovercraft"
    d.write_records("category", records)
    return Expect([], ["category.json"], "vehicle.hovercraft")


def _duplicated_frame(d: Dataset) -> Expect:
    records = d.records("sample")
    records.append(dict(records[1]))
    d.write_records("sample", records)
    return Expect([], ["sample.json", records[1]["token"]], "duplicated frame ids")


def _no_frames(d: Dataset) -> Expect:
    d.write_records("sample", [])
    return Expect([], ["sample.json"], "no frames")


def _missing_table(d: Dataset) -> Expect:
    d.table_path("sample_data").unlink()
    return Expect([], ["sample_data.json"], "missing")


def _garbled_table(d: Dataset) -> Expect:
    d.table_path("ego_pose").write_text('[{"token": ')
    return Expect([], ["ego_pose.json"], "unreadable")


def _missing_field(table: str, key: str, keyframe: bool = True):
    """Delete ``key`` from the first record of ``table`` that has it (a keyframe record for
    sample_data): the tables then no longer follow the nuScenes schema."""
    def damage(d: Dataset) -> Expect:
        records = d.records(table)
        rec = next(r for r in records if key in r and (r.get("is_key_frame", True) or not keyframe))
        del rec[key]
        d.write_records(table, records)
        return Expect([], [f"'{key}'"], "misses field")

    return damage


def _both(reason: str) -> dict[str, str]:
    return {"fail": reason, "skip": reason}


NAN = float("nan")
CASES = [
    Case("truncated-lidar", _truncate_lidar),
    Case("zero-points", _empty_lidar),
    Case("nan-point", _points_with(NAN, 1)),
    Case("inf-point", _points_with(float("inf"), 0)),
    Case("nan-intensity", _points_with(NAN, 3)),
    Case("missing-image", _missing_image),
    Case("image-is-a-folder", _image_is_a_folder),
    Case("undecodable-image", _undecodable_image),
    Case("intrinsics-2x2", _intrinsics([[1.0, 0.0], [0.0, 1.0]])),
    Case("intrinsics-3x4", _intrinsics([[100.0, 0.0, 50.0, 0.0], [0.0, 100.0, 50.0, 0.0], [0.0, 0.0, 1.0, 0.0]])),
    Case("intrinsics-empty", _intrinsics([])),
    Case("intrinsics-nan", _intrinsics([[NAN, 0.0, 50.0], [0.0, 100.0, 50.0], [0.0, 0.0, 1.0]]), _both(
        "the nuScenes adapter checks only the shape of camera_intrinsic; the finiteness check in Camera "
        "names the image file (not calibrated_sensor.json) and says 'got shape (3, 3)'")),
    Case("rotation-nan", _pose(rotation=[NAN, 0.0, 0.0, 0.0])),
    Case("rotation-zero", _pose(rotation=[0.0, 0.0, 0.0, 0.0])),
    Case("translation-2-values", _pose(translation=[1.0, 2.0])),
    Case("box-zero-size", _box(size=[0.0, 4.0, 1.5])),
    Case("box-negative-size", _box(size=[2.0, -4.0, 1.5])),
    Case("box-nan-size", _box(size=[2.0, NAN, 1.5])),
    Case("box-inf-centre", _box(translation=[float("inf"), 0.0, 0.0]), {"skip": (
        "by design, not a bug: the broken annotation fails its own frame, and the GT velocity of its track "
        "neighbours in the adjacent frames becomes NaN (unknown) since it is a difference with the broken "
        "translation; this test compares those rows with the clean run and so cannot pass")}),
    Case("unknown-category", _unknown_category),
    Case("duplicated-frame-id", _duplicated_frame),
    Case("no-frames", _no_frames),
    Case("missing-table", _missing_table),
    Case("garbled-table", _garbled_table),
    Case("annotation-without-prev", _missing_field("sample_annotation", "prev")),
    Case("sample-data-without-filename", _missing_field("sample_data", "filename")),
    Case("sample-data-without-ego-pose", _missing_field("sample_data", "ego_pose_token")),
]


def _params(mode: str):
    return [pytest.param(c, mode, id=f"{c.name}-{mode}",
                         marks=[pytest.mark.xfail(strict=True, reason=c.known_bug[mode])] if mode in c.known_bug else [])
            for c in CASES]


def _rows_of(table: pa.Table, frames) -> pa.Table:
    return table.filter(pc.is_in(table["frame_id"], pa.array(list(frames), pa.string())))


def same_rows(got: pa.Table, clean: pa.Table, root: Path, clean_root: Path) -> bool:
    """Row-for-row equality, sensor paths compared relative to their dataset root (NaN == NaN)."""
    def text(table, r):
        return json.dumps(table.to_pylist(), default=str).replace(str(r), "<dataset>")

    return got.column_names == clean.column_names and text(got, root) == text(clean, clean_root)


def assert_message(output: str, expect: Expect) -> None:
    assert "error:" in output and "fix:" in output, output
    for fragment in [*expect.where, expect.what]:
        assert fragment in output, f"{fragment!r} not in:\n{output}"
    assert "Traceback" not in output, output


def assert_written_shards_are_clean(run_dir: Path, clean: dict[str, pa.Table], bad: list[str], roots) -> None:
    """Every shard on disk has its record, holds no row of a bad frame (its record lists those as
    failed) and equals the clean rows of its other frames."""
    for stage in MAP_STAGES:
        stage_dir = run_dir / stage
        records = read_records(stage_dir)
        assert sorted(p.name for p in stage_dir.glob("part-*.parquet")) == sorted(r.file for r in records.values())
        for rec in records.values():
            failed = {f["frame_id"] for f in rec.failed}
            assert set(rec.frames) & set(bad) <= failed, f"{stage}/{rec.shard} claims a bad frame succeeded"
            rows = read_shard(stage_dir / rec.file, STAGES[stage].schema, stage=stage)
            assert not set(rows.column("frame_id").to_pylist()) & set(bad), f"{stage}/{rec.shard} has rows of a bad frame"
            good = [f for f in rec.frames if f not in failed]
            assert same_rows(rows, _rows_of(clean[stage], good), *roots), f"{stage}/{rec.shard}"
    if run_dir.exists():
        assert not temp_leftovers(run_dir)


@pytest.mark.parametrize("case,mode", _params("fail"))
def test_bad_input_stops_the_run_with_a_clear_message(case, mode, dataset, clean, small_dataset, tmp_path):
    expect = case.damage(dataset)
    run_dir = tmp_path / "run"
    result = invoke("run", *set_args(run_dir, dataset.root, 2))
    assert result.exit_code == 1, result.output
    assert_message(result.output, expect)
    assert_written_shards_are_clean(run_dir, clean, expect.frames, (dataset.root, small_dataset))
    if not expect.frames:
        assert not list(run_dir.rglob("part-*.parquet")), "a refused dataset must not produce any shard"


@pytest.mark.parametrize("case,mode", _params("skip"))
def test_on_error_skip_fails_only_the_damaged_frames(case, mode, dataset, clean, small_dataset, tmp_path):
    expect = case.damage(dataset)
    run_dir = tmp_path / "run"
    first = invoke("run", *set_args(run_dir, dataset.root, 2), "--until", SLOW_STAGE, "--on-error", "skip")
    if not expect.frames:  # dataset-level: nothing to skip
        assert first.exit_code == 1, first.output
        assert_message(first.output, expect)
        assert not list(run_dir.rglob("part-*.parquet"))
        return
    assert first.exit_code == 3, first.output
    assert f"{len(expect.frames)} frame(s) failed and were skipped" in first.output
    assert "Traceback" not in first.output

    failures = pq.read_table(run_dir / "_failures.parquet").to_pylist()
    own = [f for f in failures if f["stage"] == expect.stage]
    assert sorted(f["frame_id"] for f in own) == sorted(expect.frames)
    for f in own:
        for fragment in [*expect.where, expect.what]:
            assert fragment in f["message"], f"{fragment!r} not in {f['message']!r}"
        assert "fix:" in f["message"]
    for f in failures:
        if f["stage"] != expect.stage:
            assert f["error"] == "UpstreamFailed" and f["frame_id"] in expect.frames, f
    good = [f for f in dataset.frame_ids if f not in expect.frames]
    for stage in map_stages_of(SLOW_STAGE):
        assert same_rows(read_stage(run_dir / stage), _rows_of(clean[stage], good), dataset.root, small_dataset), stage
    assert_written_shards_are_clean(run_dir, clean, expect.frames, (dataset.root, small_dataset))


def test_debug_shows_the_traceback(dataset, tmp_path):
    _truncate_lidar(dataset)
    args = [*set_args(tmp_path / "run", dataset.root, 2), "--until", "ingest"]
    plain = subprocess.run(cli("run", *args), capture_output=True, text=True, timeout=120, env=process_env())
    debug = subprocess.run(cli("--debug", "run", *args), capture_output=True, text=True, timeout=120, env=process_env())
    assert plain.returncode == 1 and "Traceback" not in plain.stderr and "truncated" in plain.stderr
    assert debug.returncode != 0 and "Traceback" in debug.stderr and "StageError" in debug.stderr


def test_skipped_frame_is_excluded_from_every_later_stage(dataset, tmp_path):
    """The whole DAG (fit stages at two steps) with one damaged frame: every map stage after ingest
    lists it as UpstreamFailed and holds no row of it; the fit stages train on the others."""
    expect = _truncate_lidar(dataset)
    run_dir = tmp_path / "run"
    result = invoke("run", *set_args(run_dir, dataset.root, 2), "--on-error", "skip")
    assert result.exit_code == 3, result.output
    failures = pq.read_table(run_dir / "_failures.parquet").to_pylist()
    by_stage = {f["stage"]: f for f in failures}
    assert sorted(by_stage) == sorted(MAP_STAGES) and len(failures) == len(MAP_STAGES)
    assert by_stage["ingest"]["error"] == "DataError"
    for stage in MAP_STAGES:
        assert by_stage[stage]["frame_id"] == expect.frames[0]
        assert stage == "ingest" or by_stage[stage]["error"] == "UpstreamFailed"
        frames = set(read_stage(run_dir / stage).column("frame_id").to_pylist())
        assert expect.frames[0] not in frames, stage
    for name, stage in STAGES.items():
        if stage.kind == "fit":
            assert (run_dir / name / "artifact").is_dir(), name
