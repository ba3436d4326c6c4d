"""One module per pipeline stage. A module registers its stage by defining ``STAGE: Stage``.

The registry is every module of this package that defines ``STAGE``, plus plugin modules: those
named by the ``labelfactory.stages`` entry-point group of installed packages, and those listed
(comma-separated) in the ``LABELFACTORY_STAGE_MODULES`` environment variable. The run order is
computed from the stages' inputs (:mod:`labelfactory.runtime.dag`), never from this listing.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
from functools import lru_cache

from labelfactory.runtime.stage import Stage

PLUGIN_ENV = "LABELFACTORY_STAGE_MODULES"


@lru_cache(maxsize=1)
def _entry_point_modules() -> tuple[str, ...]:
    from importlib.metadata import entry_points

    return tuple(ep.value.split(":")[0] for ep in entry_points(group="labelfactory.stages"))


def _plugin_modules() -> list[str]:
    named = list(_entry_point_modules())
    listed = [m.strip() for m in os.environ.get(PLUGIN_ENV, "").split(",") if m.strip()]
    return list(dict.fromkeys(named + listed))


@lru_cache(maxsize=1)
def _package_modules() -> tuple[str, ...]:
    return tuple(sorted(f"{__name__}.{m.name}" for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_")))


def stage_modules() -> list[str]:
    """Every module that may register stages: this package's, then the plugins'."""
    return list(dict.fromkeys([*_package_modules(), *_plugin_modules()]))


def _stages_of(module: str) -> list[Stage]:
    from labelfactory.errors import ConfigError

    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        if module.startswith(f"{__name__}."):
            raise
        raise ConfigError(f"cannot import stage plugin {module!r}: {exc}", where=PLUGIN_ENV,
                          fix="install the package that provides it, or remove it from the list") from None
    found = [getattr(mod, "STAGE", None), *getattr(mod, "STAGES", ())]
    return [st for st in found if isinstance(st, Stage)]


def all_stages() -> dict[str, Stage]:
    """Name -> Stage for every registered stage, in DAG order. A module registers ``STAGE`` (one
    stage) or ``STAGES`` (several)."""
    from labelfactory.runtime.dag import Dag

    return dict(Dag([st for m in stage_modules() for st in _stages_of(m)]).stages)
