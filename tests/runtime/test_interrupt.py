"""Long work speaks: SIGINT/SIGTERM say what was kept and how to resume, ``status`` shows the
interruption until a later run finishes, and a finished run ends with a summary."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from labelfactory.store.manifest import read_records
from tests.distributed.cluster import process_env
from tests.distributed.faults import PLAN_ENV, Faults
from tests.distributed.pipeline import finished_shards, invoke, write_config

STAGE = "gbs"


def _driver(*args: str) -> list[str]:
    code = "from tests.distributed import faults; faults.install(); from labelfactory.cli import main; main()"
    return [sys.executable, "-c", code, *args]


@pytest.mark.slow
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_a_signal_mid_stage_says_what_was_kept_and_how_to_resume(sig, code, tiny_dataset, tmp_path):
    faults = Faults(tmp_path / "plan.json", tmp_path / "faults")
    faults.plan(STAGE, "slow", seconds=0.3)
    cfg = write_config(tmp_path / "run.toml", tmp_path / "run", tiny_dataset, shard_size=1)
    env = process_env({PLAN_ENV: str(faults.plan_path)})
    # A job started in the background (`cmd &` without job control, as CI wrappers do) inherits an
    # ignored SIGINT, and Python then never raises KeyboardInterrupt: give the driver the default.
    proc = subprocess.Popen(_driver("run", "--config", str(cfg), "--until", STAGE), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    stage_dir = tmp_path / "run" / STAGE
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and len(read_records(stage_dir)) < 2:
        time.sleep(0.01)
    assert proc.poll() is None, "the stage finished before the signal: the slow fault did not hold it"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    kept = finished_shards(stage_dir)
    assert f"interrupted ({sig.name}) during {STAGE}: kept {kept} finished shard(s) of {STAGE}" in err, err
    assert f"resume with: labelfactory run -c {cfg}" in err
    assert "Traceback" not in err
    status = invoke("status", "--config", str(cfg))
    assert f"interrupted ({sig.name}) during {STAGE}" in status.output, status.output
    faults.clear()
    again = subprocess.run(_driver("run", "--config", str(cfg), "--until", STAGE), capture_output=True, text=True,
                           env=env, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"{kept} reused" in again.stderr
    assert "interrupted" not in invoke("status", "--config", str(cfg)).output


def test_a_finished_run_ends_with_a_summary(tiny_dataset, tmp_path):
    cfg = write_config(tmp_path / "run.toml", tmp_path / "run", tiny_dataset, shard_size=4)
    result = invoke("run", "--config", str(cfg), "--until", "gbs")
    assert result.exit_code == 0, result.output
    assert "run finished in" in result.output and str(tmp_path / "run") in result.output
    assert "failures: none" in result.output and f"next: labelfactory status -c {cfg}" in result.output
