"""The detector-backend registry of the ``detect2d`` stage.

A module of :mod:`labelfactory.detectors` that defines ``BACKEND = Backend(...)`` is a backend:
``detect2d.backend = "<name>"`` selects it, and its ``config_type`` (if any) becomes the
``[detect2d.<name>]`` sub-table. Adding a backend is one new module (plus its tests); the stage
itself has no per-backend code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from pydantic import BaseModel

from labelfactory.detectors.base import Detector2D
from labelfactory.registry import registered


def _no_inputs(section: Any) -> list[str]:
    return []


def _no_resources(section: Any) -> dict[str, float]:
    return {}


@dataclass(frozen=True)
class Backend:
    """One registered 2D detection backend. Every callable receives the ``detect2d`` section.

    ``build(section, classes, config)``: the :class:`Detector2D`, once per shard (``classes``:
    the prompted classes in vocabulary order; ``config``: the run config). ``metadata(section)``:
    the backend's shard-metadata entries (``detector``, ``simulated`` and details).
    ``config_type``: the options model of ``[detect2d.<name>]``, None when it has none.
    ``external_inputs(section)``: the files or folders it reads, for freshness checks.
    ``resources(section)``: the dask worker resources its tasks need (``{"GPU": 1}`` for a model
    on a GPU).
    """

    name: str
    build: Callable[[Any, tuple[str, ...], Any], Detector2D]
    metadata: Callable[[Any], dict[str, str]]
    config_type: type[BaseModel] | None = None
    external_inputs: Callable[[Any], list[str]] = _no_inputs
    resources: Callable[[Any], dict[str, float]] = _no_resources


def backends() -> dict[str, Backend]:
    """name -> :class:`Backend` for every ``BACKEND`` defined in a module of :mod:`labelfactory.detectors`."""
    return registered("labelfactory.detectors", "BACKEND", Backend, "name")
