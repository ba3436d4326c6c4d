"""Every benchmark script runs: ``bench/<name>.py --smoke`` (tiny sizes, no timing asserts) must
exit 0, so a script cannot rot between the times someone reads its numbers. A new script takes
``--smoke`` too (or gets its tiny arguments in :data:`SMOKE_ARGS`); :data:`SMOKE_CHECKS` holds what
a script's smoke output must show beyond that (its sections ran)."""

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


def check_scale(stdout: str) -> None:
    """bench/scale.py: the dask comparison ran on one warm cluster, its start-up reported apart,
    with a row for every sharded (non-fit) stage."""
    from labelfactory.stages import all_stages

    marker = "cluster start-up (not in the rows)"
    assert marker in stdout, "no dask comparison on a warm cluster in the output"
    table = stdout.split(marker, 1)[1].split("| **all of them**", 1)[0]
    rows = [line.split("|")[1].strip() for line in table.splitlines() if line.startswith("| ")][1:]  # less the header
    assert rows == [n for n, s in all_stages().items() if s.kind != "fit"]


def check_map_profile(stdout: str) -> None:
    """bench/map_profile.py: one section per source and map stage, in DAG order, each with a
    non-empty self-time and cumulative-time table (share column filled)."""
    from labelfactory.stages import all_stages

    sections = stdout.split("\n### ")[1:]
    names = [s.split(":", 1)[0] for s in sections]
    assert names == [n for n, s in all_stages().items() if s.kind in ("source", "map")]
    for name, section in zip(names, sections):
        for title in ("by self time:", "by cumulative time:"):
            table = section.split(title, 1)[1].strip().split("\n\n", 1)[0].splitlines()
            assert len(table) > 2 and all(row.rstrip().endswith("% |") for row in table[2:]), f"{name}: {title} {table}"


SMOKE_CHECKS = {"scale.py": check_scale, "map_profile.py": check_map_profile}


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
    if script in SMOKE_CHECKS:
        SMOKE_CHECKS[script](proc.stdout)
