"""The detector-backend registry of the ``detect2d`` stage.

A module that defines ``BACKEND = Backend(...)`` is a backend: the modules of
:mod:`labelfactory.detectors`, plus plugin modules named by the ``labelfactory.detectors``
entry-point group of installed packages or listed (comma-separated) in the
``LABELFACTORY_DETECTOR_MODULES`` environment variable. ``detect2d.backend = "<name>"`` selects
it, and its ``config_type`` (if any) becomes the ``[detect2d.<name>]`` table of its section
(:mod:`labelfactory.detectors.section`). Adding a backend is one new module (plus its tests); the
stage itself has no per-backend code.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cache
from typing import Any, Callable

from pydantic import BaseModel

from labelfactory.detectors.base import Detector2D
from labelfactory.errors import ConfigError
from labelfactory.registry import registered

PLUGIN_ENV = "LABELFACTORY_DETECTOR_MODULES"
PLUGIN_GROUP = "labelfactory.detectors"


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
    on a GPU). ``nms_iou``: the default of ``detect2d.nms_iou`` under this backend.
    ``moved_keys``: keys of its table that were ``[detect2d]`` keys before the section became a
    union (the old spelling is refused naming the new key; cache keys still hash them there).
    ``reads_adapter``: the backend reads the dataset adapter (its 2D annotations); ``build`` then
    also receives ``adapter=``, the driver's adapter of the shard's frames in a run (so no worker
    reads the dataset's index), None outside one.
    """

    name: str
    build: Callable[[Any, tuple[str, ...], Any], Detector2D]
    metadata: Callable[[Any], dict[str, str]]
    config_type: type[BaseModel] | None = None
    external_inputs: Callable[[Any], list[str]] = _no_inputs
    resources: Callable[[Any], dict[str, float]] = _no_resources
    nms_iou: float = 0.5
    moved_keys: tuple[str, ...] = ()
    reads_adapter: bool = False


@cache
def _entry_point_modules() -> tuple[str, ...]:
    from importlib.metadata import entry_points

    return tuple(ep.value.split(":")[0] for ep in entry_points(group=PLUGIN_GROUP))


def plugin_modules() -> tuple[str, ...]:
    """Modules named by the entry-point group and the environment variable, in that order."""
    named = list(_entry_point_modules())
    listed = [m.strip() for m in os.environ.get(PLUGIN_ENV, "").split(",") if m.strip()]
    return tuple(dict.fromkeys(named + listed))


@cache
def _with_plugins(modules: tuple[str, ...]) -> dict[str, Backend]:
    import importlib

    found = dict(registered("labelfactory.detectors", "BACKEND", Backend, "name"))
    for module in modules:
        try:
            record = getattr(importlib.import_module(module), "BACKEND", None)
        except ImportError as exc:
            raise ConfigError(f"cannot import detector plugin {module!r}: {exc}", where=PLUGIN_ENV,
                              fix="install the package that provides it, or remove it from the list") from None
        if isinstance(record, Backend):
            if record.name in found and found[record.name] is not record:
                raise ValueError(f"{module}: BACKEND {record.name!r} is registered twice")
            found[record.name] = record
    return found


def backends() -> dict[str, Backend]:
    """name -> :class:`Backend` for every ``BACKEND`` of :mod:`labelfactory.detectors` and the plugins."""
    return _with_plugins(plugin_modules())
