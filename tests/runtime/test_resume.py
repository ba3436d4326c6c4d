"""SIGKILL the driver in the middle of a stage; the rerun recomputes only unfinished shards."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from labelfactory.store.manifest import read_records
from labelfactory.store.shards import read_stage
from tests.distributed.pipeline import finished_shards
from tests.tables import tables_equal


def _cmd(cfg_path: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "labelfactory", "run", "--config", str(cfg_path), *extra]


def _write_cfg(path: Path, run_dir: Path, dataset: Path) -> Path:
    path.write_text(
        f'[run]\ndir = "{run_dir}"\nshard_size = 1\n'
        f'[dataset]\nkind = "nuscenes"\nroot = "{dataset}"\nversion = "v1.0-synthetic"\n'
    )
    return path


@pytest.mark.slow
def test_sigkill_mid_stage_then_resume_matches_uninterrupted(tiny_dataset, tmp_path):
    stage = os.environ.get("LF_RESUME_STAGE", "ingest")
    ref_cfg = _write_cfg(tmp_path / "ref.toml", tmp_path / "ref", tiny_dataset)
    subprocess.run(_cmd(ref_cfg, "--until", stage), check=True, capture_output=True)
    reference = read_stage(tmp_path / "ref" / stage)
    total = len(read_records(tmp_path / "ref" / stage))

    cfg = _write_cfg(tmp_path / "kill.toml", tmp_path / "killed", tiny_dataset)
    for attempt in range(5):
        proc = subprocess.Popen(_cmd(cfg, "--until", stage), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        stage_dir = tmp_path / "killed" / stage
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if len(read_records(stage_dir)) >= 2:
                break
            time.sleep(0.002)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        done = finished_shards(stage_dir)
        if 0 < done < total:
            break
        import shutil

        shutil.rmtree(tmp_path / "killed", ignore_errors=True)
    else:
        pytest.fail("could not kill the run in the middle of the stage")

    out = subprocess.run(_cmd(cfg, "--until", stage), check=True, capture_output=True, text=True)
    assert f"{done} reused, {total - done} computed" in out.stderr
    resumed = read_stage(tmp_path / "killed" / stage)
    drop = [c for c in resumed.column_names if c.endswith("_path")]
    assert tables_equal(resumed, reference, drop=tuple(drop))
    assert not [p for p in stage_dir.rglob(".*") if p.name != ".lock"], "no temp files may survive"
