"""The configuration reference: every key of a run config with its value and a one-line description.

:func:`config_reference` renders a validated config as TOML text in which every section and key
appears, keys whose value is None included (as a commented-out line, since TOML has no null),
each preceded by its description as a ``#`` comment. A section with a ``reference_alternatives()``
method (``{table: (choice, model)}``, e.g. the other backends' tables of ``[detect2d]``) also
gets those tables, commented out, after its own. The description of a field is its pydantic
``description``, else the ``#:`` comment above its declaration (or its trailing ``# ...``
comment) in the section class or a base class, else the ``name``: text item of the class
docstring. The text parses back (``tomllib``) to the same config.
"""

from __future__ import annotations

import inspect
import json
import math
import re
from functools import lru_cache
from typing import Any

from pydantic import BaseModel

_FIELD = re.compile(r"^\s+([A-Za-z_][A-Za-z0-9_]*)\s*:")
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
#: "``name``: text" items of a class docstring (text up to the next item or sentence end).
_DOC_ITEM = re.compile(r"``([a-z_][a-z0-9_]*)``(?: \([^)]*\))?: (.+?)(?=(?:[.;] |, )``[a-z_][a-z0-9_]*``(?: \([^)]*\))?: |\. [A-Z]|\.$|$)")


@lru_cache(maxsize=None)
def _source_docs(cls: type) -> dict[str, str]:
    """``field -> text`` of the ``#:`` comments directly above field declarations in ``cls``'s source."""
    try:
        lines = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return {}
    docs: dict[str, str] = {}
    pending: list[str] = []
    for line in lines:
        stripped = line.strip()
        if stripped.startswith("#:"):
            pending.append(stripped[2:].strip())
            continue
        match = _FIELD.match(line)
        if match and (pending or "  # " in line):
            docs.setdefault(match.group(1), " ".join(pending) or line.split("  # ", 1)[1].strip())
        pending = []
    for name, text in _DOC_ITEM.findall(" ".join((cls.__doc__ or "").split())):
        docs.setdefault(name, text.strip().rstrip(".;,") + ".")
    return docs


def field_description(cls: type[BaseModel], name: str) -> str:
    """One line describing field ``name`` of section class ``cls`` ("" when nothing documents it)."""
    info = cls.model_fields[name]
    if info.description:
        return " ".join(info.description.split())
    for klass in cls.__mro__:
        if isinstance(klass, type) and issubclass(klass, BaseModel) and name in _source_docs(klass):
            return _source_docs(klass)[name]
    return ""


def _key(name: str) -> str:
    return name if _BARE_KEY.match(name) else json.dumps(name)


def toml_literal(value: Any) -> str:
    """``value`` as one-line TOML (strings, numbers, booleans, arrays, inline tables)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    if isinstance(value, dict):
        items = [f"{_key(str(k))} = {toml_literal(v)}" for k, v in value.items() if v is not None]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    raise TypeError(f"no TOML form for {value!r}")


def _first_line(doc: str | None) -> str:
    text = " ".join((doc or "").strip().split("\n\n")[0].split())
    return text.replace("``", "`")


def _section(model: BaseModel, path: str, out: list[str]) -> None:
    cls = type(model)
    out.append("")
    doc = _first_line(cls.__doc__)
    if doc and cls.__doc__ is not BaseModel.__doc__:
        out.append(f"# {doc}")
    out.append(f"[{path}]")
    subs: list[tuple[str, BaseModel]] = []
    for name in cls.model_fields:
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            subs.append((name, value))
            continue
        desc = field_description(cls, name).replace("``", "`")
        if desc:
            out.append(f"# {desc}")
        if value is None:
            out.append(f"# {_key(name)} = (not set)")
        else:
            out.append(f"{_key(name)} = {toml_literal(_plain(value))}")
    for name, value in subs:
        desc = field_description(cls, name).replace("``", "`")
        if desc:
            out.append("")
            out.append(f"# {path}.{name}: {desc}")
        _section(value, f"{path}.{_key(name)}", out)
    for name, (choice, value) in getattr(model, "reference_alternatives", dict)().items():
        alt: list[str] = []  # a table the section holds under another choice: printed commented out
        _section(value, f"{path}.{_key(name)}", alt)
        out += ["", f"# with {choice} (set it, then uncomment the table):"]
        out += [ln if not ln or ln.startswith("#") else f"# {ln}" for ln in alt[1:]]


def _plain(value: Any) -> Any:
    """JSON-mode form of a field value (enums, paths, tuples -> plain TOML types)."""
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    return json.loads(json.dumps(value, default=str))


def config_reference(cfg: BaseModel) -> str:
    """``cfg`` as commented TOML: every section and key (None values commented out), each with
    its description. Parses back to the same configuration."""
    out = ["# labelfactory run configuration: every key, its value and what it does.",
           "# Keys shown as `# key = (not set)` have no value (None); set them in your config file."]
    for name in type(cfg).model_fields:
        _section(getattr(cfg, name), _key(name), out)
    return "\n".join(out).strip() + "\n"
