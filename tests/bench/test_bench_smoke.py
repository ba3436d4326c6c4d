"""Every benchmark script runs: ``bench/<name>.py --smoke`` (tiny sizes, no timing asserts) must
exit 0, so a script cannot rot between the times someone reads its numbers. A new script takes
``--smoke`` too (or gets its tiny arguments in :data:`SMOKE_ARGS`)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.conftest import REPO

BENCH = REPO / "bench"
#: Scripts that have no ``--smoke`` flag: their tiny arguments.
SMOKE_ARGS: dict[str, list[str]] = {"gbs_memory.py": ["--boxes", "20", "40"]}
SCRIPTS = sorted(p.name for p in BENCH.glob("*.py"))


def test_there_are_bench_scripts():
    assert {"pipeline.py", "models.py", "gbs.py"} <= set(SCRIPTS)


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_bench_script_runs_in_smoke_mode(script, tmp_path):
    args = SMOKE_ARGS.get(script, ["--smoke"])
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TMPDIR": str(tmp_path)}
    proc = subprocess.run([sys.executable, str(BENCH / script), *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=540)
    tail = (proc.stdout + proc.stderr)[-3000:]
    assert proc.returncode == 0, f"bench/{script} {' '.join(args)} failed (exit {proc.returncode}):\n{tail}"
    assert proc.stdout.strip(), f"bench/{script} printed nothing"
