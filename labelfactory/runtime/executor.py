"""Executors: run shard tasks serially or on a dask.distributed cluster, yielding as they finish.

Tasks are top-level functions of small picklable arguments that write their own shard and return
a small record dict, so a worker's death never loses finished work: disk is the source of truth and
futures are released as soon as their record is read.
"""

from __future__ import annotations

import functools
import logging
import os
from typing import Any, Callable, Iterator, Protocol

from labelfactory.errors import LabelFactoryError

log = logging.getLogger(__name__)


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

        from labelfactory.errors import ConfigError

        address = address or os.environ.get("DASK_SCHEDULER_ADDRESS") or None
        self.retries = retries
        self._cluster = None
        if address:
            try:
                self.client = Client(address, timeout="30s")
            except (ValueError, OSError, TimeoutError) as exc:
                raise ConfigError(f"cannot connect to the dask scheduler {address}: {exc}", where="--scheduler",
                                  fix="start one with `dask scheduler` (and `dask worker ADDRESS`), or check the address "
                                      "(tcp://HOST:PORT); omit --scheduler to run locally") from None
        else:
            self._cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
            )
            self.client = Client(self._cluster)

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
        from distributed import as_completed

        if not tasks:
            return
        futures = self.client.map(functools.partial(guarded, fn), tasks, key=keys, pure=False, retries=self.retries,
                                  resources=self._usable_resources(resources))
        task_of = {f.key: t for f, t in zip(futures, tasks)}
        for fut in as_completed(futures, raise_errors=False):
            task = task_of[fut.key]
            if fut.status == "finished":
                result = fut.result()
            else:
                result = fut.exception()
            fut.release()
            yield task, result

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_executor(workers: int = 1, scheduler: str = "", retries: int = 1):
    """Serial for one worker and no scheduler; dask otherwise."""
    scheduler = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS", "")
    if scheduler or workers > 1:
        return DaskExecutor(address=scheduler or None, workers=max(workers, 1), retries=retries)
    return SerialExecutor(retries=retries)
