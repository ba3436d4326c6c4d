"""Executors: run shard tasks serially or on a dask.distributed cluster, yielding as they finish.

Tasks are top-level functions of small picklable arguments that write their own shard and return
a small record dict, so a worker's death never loses finished work: disk is the source of truth and
futures are released as soon as their record is read.
"""

from __future__ import annotations

import functools
import logging
import os
import threading
import time
from typing import Any, Callable, Iterator, Protocol

from labelfactory.errors import ConfigError, LabelFactoryError, StageError

log = logging.getLogger(__name__)
#: How long to wait for a scheduler to answer, for tasks to finish between liveness checks, and
#: for a worker to appear on a cluster that has none before giving up.
CONNECT_TIMEOUT_S = 30.0
POLL_S = 2.0
NO_WORKERS_TIMEOUT_S = 60.0


class Executor(Protocol):
    """What the runner needs of an executor.

    ``run`` yields ``(task, result or exception)`` as tasks finish. ``concurrent``: tasks are in
    flight at once, so the runner reads every result before stopping on a failure (work already
    running still writes its shard); a non-concurrent executor may be left at the first failure.
    ``can_place(resources)``: some worker advertises ``resources``, so a resource-tagged fit stage
    is sent there instead of running in the driver.
    """

    concurrent: bool

    def run(self, fn: Callable, tasks: list, keys: list[str], resources: dict | None = None) -> Iterator[tuple[Any, Any]]: ...

    def can_place(self, resources: dict) -> bool: ...

    def close(self) -> None: ...


class SerialExecutor:
    """Runs tasks one after another in this process. ``retries`` applies to unexpected errors only:
    a :class:`LabelFactoryError` (bad input) is deterministic and not retried."""

    concurrent = False

    def __init__(self, retries: int = 0):
        self.retries = retries

    def run(self, fn: Callable, tasks: list, keys: list[str], resources: dict | None = None) -> Iterator[tuple[Any, Any]]:
        for task in tasks:
            for attempt in range(self.retries + 1):
                try:
                    yield task, fn(task)
                    break
                except LabelFactoryError as exc:
                    yield task, exc
                    break
                except Exception as exc:  # noqa: BLE001 - reported to the caller, never swallowed
                    if attempt == self.retries:
                        yield task, exc

    def can_place(self, resources: dict) -> bool:
        return False

    def close(self) -> None:
        pass


def guarded(fn: Callable, task: Any) -> Any:
    """Run ``fn(task)`` on a worker, returning (not raising) bad-input errors: they are
    deterministic, so dask must not retry them; crashes and lost workers are still retried."""
    try:
        return fn(task)
    except LabelFactoryError as exc:
        return exc


class DaskExecutor:
    """Runs tasks on dask.distributed: an existing scheduler (``address``, or the
    ``DASK_SCHEDULER_ADDRESS`` env var) or a LocalCluster of ``workers`` processes with one thread each."""

    concurrent = True

    def __init__(self, address: str | None = None, workers: int = 2, retries: int = 1):
        from distributed import Client, LocalCluster

        address = address or os.environ.get("DASK_SCHEDULER_ADDRESS") or None
        self.retries = retries
        self._cluster = None
        if address:
            self.client = _connect(address)
        else:
            try:
                self._cluster = LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=logging.ERROR,
                    env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
                )
                self.client = Client(self._cluster)
            except Exception as exc:  # noqa: BLE001 - a worker died while the cluster started
                raise StageError(f"the local dask cluster could not start: {exc}", where="--workers",
                                 fix="rerun (finished shards are kept); if it keeps failing run serially with --workers 1") from None

    @property
    def address(self) -> str:
        return self.client.scheduler.address

    def can_place(self, resources: dict) -> bool:
        return bool(resources) and self.has_resources(resources)

    def has_resources(self, resources: dict) -> bool:
        """Does some worker advertise every one of ``resources``?"""
        workers = self.client.scheduler_info().get("workers", {}).values()
        have = [w.get("resources", {}) for w in workers]
        return all(any(r.get(k, 0) >= v for r in have) for k, v in resources.items())

    def _usable_resources(self, resources: dict | None) -> dict | None:
        """Drop resources no worker advertises, so CPU-only clusters still run GPU-capable stages."""
        if not resources:
            return None
        if self.has_resources(resources):
            return resources
        log.info("no worker advertises %s; running on any worker", resources)
        return None

    def run(self, fn: Callable, tasks: list, keys: list[str], resources: dict | None = None) -> Iterator[tuple[Any, Any]]:
        from distributed import wait

        if not tasks:
            return
        futures = self.client.map(functools.partial(guarded, fn), tasks, key=keys, pure=False, retries=self.retries,
                                  resources=self._usable_resources(resources))
        task_of = {f.key: t for f, t in zip(futures, tasks)}
        pending = set(futures)
        alone_since: float | None = None
        while pending:
            try:
                done, pending = wait(pending, timeout=POLL_S, return_when="FIRST_COMPLETED")
            except TimeoutError:  # nothing finished within POLL_S
                done = set()
            for fut in done:
                result = fut.result() if fut.status == "finished" else fut.exception()
                fut.release()
                yield task_of[fut.key], result
            if done:
                alone_since = None
                continue
            if self._live_workers():
                alone_since = None
            elif alone_since is None:
                alone_since = time.monotonic()
            elif time.monotonic() - alone_since > NO_WORKERS_TIMEOUT_S:
                for fut in pending:
                    fut.release()
                raise StageError(f"the dask cluster has had no live worker for {NO_WORKERS_TIMEOUT_S:.0f} s "
                                 f"({len(pending)} task(s) waiting)", where=self.address,
                                 fix="start workers (`dask worker ADDRESS`) or rerun with --workers N; finished shards are kept")

    def _live_workers(self) -> int:
        try:
            return len(self.client.scheduler_info().get("workers", {}))
        except Exception:  # noqa: BLE001 - an unreachable scheduler has no workers for us
            return 0

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def _connect(address: str):
    """A Client of the scheduler at ``address``, or a ConfigError within :data:`CONNECT_TIMEOUT_S`
    (also for a port that is not a dask scheduler: an HTTP server, a banner)."""
    from distributed import Client

    fix = ("start one with `dask scheduler` (and `dask worker ADDRESS`), or check the address "
           "(tcp://HOST:PORT); omit --scheduler to run locally")
    box: dict[str, Any] = {}

    def attempt() -> None:
        try:
            box["client"] = Client(address, timeout=f"{CONNECT_TIMEOUT_S}s")
        except BaseException as exc:  # noqa: BLE001 - reported below (MemoryError from a banner included)
            box["error"] = exc

    thread = threading.Thread(target=attempt, daemon=True, name="dask-connect")
    thread.start()
    thread.join(CONNECT_TIMEOUT_S + 5.0)
    if thread.is_alive():
        raise ConfigError(f"no dask scheduler answered at {address} within {CONNECT_TIMEOUT_S:.0f} s "
                          "(is it a dask scheduler port?)", where="--scheduler", fix=fix)
    if "error" in box:
        exc = box["error"]
        raise ConfigError(f"cannot connect to the dask scheduler {address}: {type(exc).__name__}: {exc}"[:400],
                          where="--scheduler", fix=fix)
    return box["client"]


def make_executor(workers: int = 1, scheduler: str = "", retries: int = 1):
    """Serial for one worker and no scheduler; dask otherwise."""
    scheduler = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS", "")
    if scheduler or workers > 1:
        return DaskExecutor(address=scheduler or None, workers=max(workers, 1), retries=retries)
    return SerialExecutor(retries=retries)
