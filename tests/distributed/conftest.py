"""Fixtures of the scale-out tests: one loopback dask cluster per session, a serial reference run.

``cluster`` hands each test the session's scheduler with exactly two healthy plain workers
(killed ones are replaced, workers running outdated code restarted, extra ones stopped
afterwards) and a :class:`~tests.distributed.faults.Faults` handle whose plan the workers' fault
hooks read (no plan: no fault).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.distributed import faults
from tests.distributed.faults import Faults
from tests.distributed.cluster import LoopbackCluster
from tests.distributed.pipeline import SLOW_STAGE, run_serial

BASE_WORKERS = 2


@pytest.fixture(scope="session")
def _session_cluster(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("dask")
    plan = workdir / "plan.json"
    cluster = LoopbackCluster(workdir, env={faults.PLAN_ENV: str(plan)})
    try:
        cluster.start(workers=BASE_WORKERS)
        cluster.plan_path = plan
        yield cluster
    finally:
        cluster.close()


@pytest.fixture
def cluster(_session_cluster, tmp_path):
    """The session cluster with two healthy workers, no fault planned and nothing running."""
    c = _session_cluster
    c.remove_dead_workers()
    c.stop_stale_workers()
    while len(c.workers) < BASE_WORKERS:
        c.add_worker()
    c.wait_for(lambda: len(c.worker_names()) == len(c.workers), what="the scheduler to see exactly our workers")
    c.wait_for(c.idle, what="the cluster to be idle")
    marker_dir = tmp_path / "faults"
    marker_dir.mkdir()
    handle = Faults(c.plan_path, marker_dir)
    handle.clear()
    base = set(c.workers)
    try:
        yield c, handle
    finally:
        handle.clear()
        for name in [n for n in c.workers if n not in base and c.workers[n].alive()]:
            c.stop_worker(name)


@pytest.fixture(scope="session")
def reference(tiny_dataset, tmp_path_factory):
    """Rows of every map stage up to SLOW_STAGE from an uninterrupted serial run (shard size 4)."""
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    tables = run_serial(run_dir, tiny_dataset, until=SLOW_STAGE)
    yield tables
    shutil.rmtree(run_dir, ignore_errors=True)


@pytest.fixture(scope="session")
def full_reference(tiny_dataset, tmp_path_factory):
    """Rows of every registered map stage from an uninterrupted serial run of the whole DAG."""
    run_dir = tmp_path_factory.mktemp("full-reference") / "run"
    tables = run_serial(run_dir, tiny_dataset)
    yield tables
    shutil.rmtree(run_dir, ignore_errors=True)


@pytest.fixture(scope="session")
def frame_ids(reference) -> list[str]:
    return reference["ingest"].column("frame_id").to_pylist()
