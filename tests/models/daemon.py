"""Running a function in a daemonic process, as a dask worker under its nanny runs a task."""

from __future__ import annotations

import multiprocessing
from typing import Any, Callable


def _report(queue, fn: Callable, args: tuple) -> None:
    try:
        queue.put(fn(*args))
    except BaseException as exc:  # noqa: BLE001 - reported to the test
        queue.put(repr(exc))


def in_a_daemon(fn: Callable, *args) -> Any:
    """What ``fn(*args)`` returns in a forked daemonic process, or the ``repr`` of what it raised."""
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_report, args=(queue, fn, args), daemon=True)
    proc.start()
    got = queue.get(timeout=120)
    proc.join(timeout=60)
    return got
