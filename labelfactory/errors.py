"""One exception family for everything a user can get wrong.

Every error raised on bad input is a :class:`LabelFactoryError` that names *where* (a file, a
frame, a config key) and *what to do*. The CLI catches this family, prints the message and exits
non-zero without a traceback (unless ``--debug``).
"""

from __future__ import annotations

from pathlib import Path


class LabelFactoryError(Exception):
    """Base class. ``where`` names the file/frame/key; ``fix`` tells the user what to do."""

    exit_code = 1

    def __init__(self, message: str, *, where: str | Path | None = None, fix: str | None = None):
        self.message = message
        self.where = str(where) if where is not None else None
        self.fix = fix
        super().__init__(self.__str__())

    def __str__(self) -> str:
        text = self.message
        if self.where:
            text = f"{self.where}: {text}"
        if self.fix:
            text = f"{text}\n  fix: {self.fix}"
        return text

    def __reduce__(self):  # picklable across dask workers
        return (_rebuild, (type(self), self.message, self.where, self.fix))


def _rebuild(cls, message, where, fix):
    return cls(message, where=where, fix=fix)


class ConfigError(LabelFactoryError):
    """Unknown or mistyped configuration key or value."""

    exit_code = 2


class DataError(LabelFactoryError):
    """A dataset file is missing, unreadable or malformed (shapes, NaNs, empty frames)."""


class SchemaError(LabelFactoryError):
    """A Parquet file is corrupt, from another stage, or misses columns."""


class UnknownClassError(LabelFactoryError):
    """A class name is not in the vocabulary and has no mapping."""


class StageError(LabelFactoryError):
    """A stage could not run (missing upstream artifacts, failed shards)."""


class PartialRunError(LabelFactoryError):
    """Some frames failed and were skipped (``--on-error skip``); rerun to retry them."""

    exit_code = 3


def error_text(exc: BaseException) -> str:
    """An error's text without its fix line: ``where: message`` for domain errors, ``repr`` otherwise."""
    if isinstance(exc, LabelFactoryError):
        return f"{exc.where}: {exc.message}" if exc.where else exc.message
    return repr(exc)
