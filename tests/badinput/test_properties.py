"""Property tests over the damage itself (hypothesis): for any truncation length, non-finite
point, calibration shape or box size, ``labelfactory run --until ingest --on-error skip`` fails
exactly the frames the damage makes invalid, names the file, and ingests the rest unchanged."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from labelfactory.data.lidar import lidar_format
from labelfactory.store.shards import read_stage
from tests.badinput.conftest import Dataset, copy_dataset
from tests.distributed.pipeline import invoke, set_args

POINT_BYTES = lidar_format("nuscenes_bin").record_bytes
FAST = settings(max_examples=8, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _ingest(dataset: Dataset, run_dir: Path) -> tuple[int, list[dict], dict[str, dict]]:
    """Exit code, failure rows and ingested rows by frame id of a skip-mode ingest."""
    result = invoke("run", *set_args(run_dir, dataset.root, 2), "--until", "ingest", "--on-error", "skip")
    failures_path = run_dir / "_failures.parquet"
    failures = pq.read_table(failures_path).to_pylist() if failures_path.exists() else []
    rows = {r["frame_id"]: r for r in read_stage(run_dir / "ingest").to_pylist()} if (run_dir / "ingest").exists() else {}
    return result.exit_code, failures, rows


def _check(dataset: Dataset, run_dir: Path, bad: list[str], fragments: list[str]) -> dict[str, dict]:
    code, failures, rows = _ingest(dataset, run_dir)
    assert code == (3 if bad else 0)
    assert sorted(f["frame_id"] for f in failures) == sorted(bad)
    for f in failures:
        for fragment in fragments:
            assert fragment in f["message"], (fragment, f["message"])
    assert sorted(rows) == sorted(f for f in dataset.frame_ids if f not in bad)
    return rows


def _private_copy(small_dataset, clean, tmp: str) -> Dataset:
    return copy_dataset(small_dataset, clean["ingest"], Path(tmp) / "data")


@FAST
@given(points=st.integers(0, 5000), extra=st.integers(0, POINT_BYTES - 1))
@example(points=1000, extra=0)
@example(points=0, extra=0)
def test_any_truncation_fails_unless_it_keeps_whole_points(small_dataset, clean, points, extra):
    with tempfile.TemporaryDirectory() as tmp:
        d = _private_copy(small_dataset, clean, tmp)
        data = d.lidar(1).read_bytes()
        keep = points * POINT_BYTES + extra
        assert keep < len(data)
        d.lidar(1).write_bytes(data[:keep])
        whole = keep > 0 and extra == 0
        rows = _check(d, Path(tmp) / "run", [] if whole else [d.frame_ids[1]], [d.lidar(1).name, "fix:"])
        if whole:
            assert rows[d.frame_ids[1]]["num_points"] == points


@FAST
@given(point=st.floats(0.0, 1.0, exclude_max=True), column=st.integers(0, 4),
       value=st.sampled_from([float("nan"), float("inf"), float("-inf")]))
@example(point=0.5, column=4, value=float("nan"))
def test_a_non_finite_coordinate_or_intensity_fails_its_frame(small_dataset, clean, point, column, value):
    with tempfile.TemporaryDirectory() as tmp:
        d = _private_copy(small_dataset, clean, tmp)
        pts = d.points(2)
        pts[int(point * len(pts)), column] = value
        pts.tofile(d.lidar(2))
        checked = column < 4  # x, y, z, intensity; the ring index is not used
        _check(d, Path(tmp) / "run", [d.frame_ids[2]] if checked else [], [d.lidar(2).name, "NaN/inf"])


@FAST
@given(shape=st.tuples(st.integers(0, 4), st.integers(0, 4)).filter(lambda s: s != (3, 3)))
def test_an_intrinsics_matrix_of_any_other_shape_fails_its_scene(small_dataset, clean, shape):
    with tempfile.TemporaryDirectory() as tmp:
        d = _private_copy(small_dataset, clean, tmp)
        token, frames = d.camera_calibration(1)
        d.edit_calibration(token, camera_intrinsic=np.ones(shape).tolist())
        _check(d, Path(tmp) / "run", frames, ["calibrated_sensor.json", "3x3"])


SIZE = st.one_of(st.floats(0.1, 20.0), st.sampled_from([0.0, -1.5, float("nan"), float("inf")]))


@FAST
@given(size=st.tuples(SIZE, SIZE, SIZE))
@example(size=(2.0, 4.5, 1.6))
@example(size=(2.0, 0.0, 1.6))
def test_a_box_fails_its_frame_iff_a_size_is_not_positive_and_finite(small_dataset, clean, size):
    with tempfile.TemporaryDirectory() as tmp:
        d = _private_copy(small_dataset, clean, tmp)
        token = d.gt_token(3)
        d.edit_annotation(token, size=list(size))
        bad = not all(np.isfinite(s) and s > 0 for s in size)
        rows = _check(d, Path(tmp) / "run", [d.frame_ids[3]] if bad else [], ["sample_annotation.json", token])
        if not bad:
            box = next(b for b in rows[d.frame_ids[3]]["gt"] if b["gt_id"] == token)
            np.testing.assert_allclose([box["w"], box["l"], box["h"]], size, rtol=1e-6)  # nuScenes wlh -> l, w, h
