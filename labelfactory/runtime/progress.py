"""Progress display: a rich bar per stage on a terminal, one log line per shard otherwise."""

from __future__ import annotations

import sys
from contextlib import contextmanager

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


class _Bar:
    def __init__(self, progress, task, name, console, total, done):
        self.progress, self.task, self.name, self.console = progress, task, name, console
        self.total, self.done, self.failed = total, done, 0

    def advance(self, failed: bool = False) -> None:
        self.done += 1
        self.failed += failed
        if self.progress is not None:
            self.progress.advance(self.task)
        else:
            state = "FAILED" if failed else "done"
            self.console.print(f"[{self.name}] shard {self.done}/{self.total} {state}", highlight=False, markup=False)


class StageProgress:
    def __init__(self, console: Console | None = None, quiet: bool = False):
        self.console = console or Console(stderr=True)
        self.quiet = quiet

    @contextmanager
    def stage(self, name: str, total: int, done: int = 0):
        if self.console.is_terminal and not self.quiet:
            with Progress(TextColumn(f"[bold]{name:<10}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                          TimeRemainingColumn(), console=self.console, transient=False) as progress:
                task = progress.add_task(name, total=total, completed=done)
                yield _Bar(progress, task, name, self.console, total, done)
        else:
            yield _Bar(None, None, name, self.console, total, done)

    def note(self, text: str) -> None:
        """A one-line ``warning:`` (unless quiet)."""
        if not self.quiet:
            self.console.print(f"warning: {text}", highlight=False, markup=False)

    def summary(self, result) -> None:
        if self.quiet:
            return
        msg = (f"{result.stage}: {result.total} shard(s), {result.reused} reused, {result.computed} computed"
               f"{f', {len(result.failed_shards)} FAILED' if result.failed_shards else ''}"
               f"{f', {result.failed_frames} frame(s) skipped' if result.failed_frames else ''} in {result.seconds:.1f} s")
        self.console.print(msg, highlight=False, markup=False)


def is_tty() -> bool:
    return sys.stderr.isatty()
