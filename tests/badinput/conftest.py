"""Fixtures of the bad-input suite: a 4-frame, 2-scene synthetic dataset, its clean run, and a
private copy per test that the test breaks on purpose."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from tests.distributed.pipeline import SLOW_STAGE, run_serial

TABLES = "v1.0-synthetic"


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """4 synthetic frames in 2 scenes at 200x112 (read-only: tests break copies of it)."""
    from labelfactory.data.synthetic import generate

    root = tmp_path_factory.mktemp("badinput") / "small"
    generate(root, frames=4, scenes=2, seed=3, width=200, height=112)
    return root


@pytest.fixture(scope="session")
def clean(small_dataset, tmp_path_factory) -> dict[str, pa.Table]:
    """Rows of every map stage up to SLOW_STAGE, from a serial run of the intact dataset."""
    return run_serial(tmp_path_factory.mktemp("badinput-clean") / "run", small_dataset, shard_size=2, until=SLOW_STAGE)


@dataclass
class Dataset:
    """A private copy of the small dataset with helpers to break it. ``frames``: the clean ingest
    rows (lidar/image paths point into the copy)."""

    root: Path
    frames: list[dict]

    @property
    def frame_ids(self) -> list[str]:
        return [f["frame_id"] for f in self.frames]

    def table_path(self, name: str) -> Path:
        return self.root / TABLES / f"{name}.json"

    def records(self, name: str) -> list[dict]:
        return json.loads(self.table_path(name).read_text())

    def write_records(self, name: str, records: list[dict]) -> None:
        self.table_path(name).write_text(json.dumps(records))  # NaN/Infinity allowed, as json.loads reads them

    def lidar(self, k: int) -> Path:
        return Path(self.frames[k]["lidar_path"])

    def image(self, k: int, camera: str = "CAM_BACK") -> Path:
        return Path(next(c["image_path"] for c in self.frames[k]["cameras"] if c["name"] == camera))

    def points(self, k: int) -> np.ndarray:
        return np.fromfile(self.lidar(k), dtype=np.float32).reshape(-1, 5)

    def camera_calibration(self, k: int, camera: str = "CAM_FRONT") -> tuple[str, list[str]]:
        """Token of the calibrated_sensor record frame ``k``'s ``camera`` uses, and every frame using it."""
        wanted = f"samples/{camera}/"
        by_sample = {sd["sample_token"]: sd["calibrated_sensor_token"] for sd in self.records("sample_data")
                     if sd["is_key_frame"] and sd["filename"].startswith(wanted)}
        token = by_sample[self.frame_ids[k]]
        return token, [f for f in self.frame_ids if by_sample.get(f) == token]

    def edit_calibration(self, token: str, **fields) -> None:
        records = self.records("calibrated_sensor")
        next(r for r in records if r["token"] == token).update(fields)
        self.write_records("calibrated_sensor", records)

    def gt_token(self, k: int) -> str:
        """An annotation of frame ``k`` that maps to a detection class (so ingest reads it)."""
        return self.frames[k]["gt"][0]["gt_id"]

    def edit_annotation(self, token: str, **fields) -> None:
        records = self.records("sample_annotation")
        next(r for r in records if r["token"] == token).update(fields)
        self.write_records("sample_annotation", records)


def copy_dataset(source: Path, clean_frames: pa.Table, dest: Path) -> Dataset:
    shutil.copytree(source, dest)
    frames = json.loads(json.dumps(clean_frames.to_pylist()).replace(str(source), str(dest)))
    return Dataset(dest, frames)


@pytest.fixture
def dataset(small_dataset, clean, tmp_path) -> Dataset:
    return copy_dataset(small_dataset, clean["ingest"], tmp_path / "data")
