"""Extension by registration: collect the records that the modules of a package define.

A package's extension point is a module-level name (``ADAPTER`` in :mod:`labelfactory.data`,
``BACKEND`` in :mod:`labelfactory.detectors`) holding a record with a unique key; adding an
extension is adding a module that defines it.
"""

from __future__ import annotations

import functools
import importlib
import operator
import pkgutil
from typing import Callable, TypeVar

T = TypeVar("T")


def collect(package: str, attr: str, record_type: type[T], key: Callable[[T], str]) -> dict[str, T]:
    """key -> record for every ``<package>.<module>.<attr>`` that is a ``record_type``, modules in
    name order (sub-packages and ``_private`` modules are not searched). A key defined twice is an error."""
    pkg = importlib.import_module(package)
    found: dict[str, T] = {}
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if info.ispkg or info.name.startswith("_"):
            continue
        record = getattr(importlib.import_module(f"{package}.{info.name}"), attr, None)
        if isinstance(record, record_type):
            name = key(record)
            if name in found:
                raise ValueError(f"{package}: {attr} {name!r} is registered twice")
            found[name] = record
    return found


@functools.cache
def registered(package: str, attr: str, record_type: type[T], key_attr: str) -> dict[str, T]:
    """:func:`collect` keyed by the records' ``key_attr`` attribute, collected once per process."""
    return collect(package, attr, record_type, operator.attrgetter(key_attr))
