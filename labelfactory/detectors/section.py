"""The ``[detect2d]`` config section: a union of one section per registered backend, discriminated by ``backend``.

:class:`Detect2DConfig` holds the keys every backend shares (``backend``, ``nms_iou``,
``min_score``). Each registered :class:`~labelfactory.detectors.registry.Backend` contributes its
section, :func:`section_type`: ``backend: Literal["<name>"]``, the backend's ``nms_iou`` default
and, when the backend has options, the ``[detect2d.<name>]`` table (its ``config_type``).
``Detect2DConfig(backend="file", ...)`` and validating a dict against :class:`Detect2DConfig`
build the selected backend's section. Refused, naming the key and the fix: an unregistered
``backend``, the table of another backend than the selected one, and a key that moved into a
backend's table (``detect2d.prompt_templates`` is ``detect2d.hf.prompt_templates``).

Cache keys: :meth:`Detect2DConfig.hash_view` is the section as the flat model before the union
dumped it (every table of :data:`LEGACY_TABLES` at its defaults, the selected backend's with its
values, its moved keys at the top level), so an existing run stays fresh.
"""

from __future__ import annotations

from functools import cache
from typing import Any, Literal

from pydantic import BaseModel, Field, create_model, model_validator

from labelfactory.config import Section
from labelfactory.detectors.registry import Backend, backends

#: the backend of a ``[detect2d]`` section that names none.
DEFAULT_BACKEND = "simulated"
#: the backends whose tables every cache key carries (at their defaults when not selected): the
#: tables of the section before it became a union.
LEGACY_TABLES = ("file", "hf", "simulated")


class Detect2DConfig(Section):
    """The detect2d section: `backend` picks a registered backend; `[detect2d.<backend>]` holds its options."""

    #: a registered backend: "simulated" (projected GT with a noise model), "hf" (a local
    #: OWLv2 / OWL-ViT / Grounding DINO), "file" (imported detections), "dataset" (the dataset's 2D boxes).
    backend: str = DEFAULT_BACKEND
    #: per camera and class 2D NMS IoU threshold (>= 1 disables NMS); default 0.5, 1.0 (no NMS) for
    #: the file backend, whose imported detections have had their detector's own NMS.
    nms_iou: float = Field(0.5, ge=0.0, le=1.0)
    #: detections scoring below this are dropped (and counted in the shard metadata).
    min_score: float = Field(0.1, ge=0.0, le=1.0)

    def __new__(cls, *args: Any, **data: Any):
        if cls is Detect2DConfig and data.get("backend", DEFAULT_BACKEND) in backends():
            return section_type(data.get("backend", DEFAULT_BACKEND))(**data)
        return super().__new__(cls)

    @model_validator(mode="wrap")
    @classmethod
    def _dispatch_on_backend(cls, data: Any, handler):
        if isinstance(data, Detect2DConfig) and cls is Detect2DConfig:
            return data
        if not isinstance(data, dict):
            return handler(data)
        name = _selected(data, cls.model_fields["backend"].default)
        _refuse_foreign_keys(data, name)
        if cls is Detect2DConfig:
            return section_type(name).model_validate(data)
        return handler(data)

    def reference_alternatives(self) -> dict[str, tuple[str, BaseModel]]:
        """``name -> (the choice that selects it, its table at the defaults)`` for every other backend
        with options: what ``labelfactory config`` prints, commented out, after the selected one."""
        return {name: (f'detect2d.backend = "{name}"', spec.config_type()) for name, spec in backends().items()
                if spec.config_type is not None and name != self.backend}

    def __reduce__(self):
        return (_rebuild, (self.model_dump(mode="json"),))

    def hash_view(self) -> dict:
        """The section as the stage's cache key hashes it (see the module docstring)."""
        view: dict[str, Any] = {}
        for name in LEGACY_TABLES:
            spec = backends()[name]
            view.update(_lifted(spec, spec.config_type().model_dump(mode="json")))
        own = self.model_dump(mode="json")
        if self.backend in own:
            own.update(_lifted(backends()[self.backend], own.pop(self.backend)))
        return view | own


def _rebuild(data: dict) -> Detect2DConfig:
    return Detect2DConfig.model_validate(data)


def _lifted(spec: Backend, table: dict) -> dict:
    """``{<name>: table}`` with the backend's moved keys taken out of the table to the top level."""
    table = dict(table)
    return {key: table.pop(key) for key in spec.moved_keys if key in table} | {spec.name: table}


def _selected(data: dict, default: str = DEFAULT_BACKEND) -> str:
    """The backend ``data`` selects; an unregistered name is a validation error listing the registered ones."""
    name = data.get("backend", default)
    names = sorted(backends())
    if name not in names:
        listed = ", ".join(repr(n) for n in names[:-1]) + f" or {names[-1]!r}" if len(names) > 1 else repr(names[0])
        raise ValueError(f"detect2d.backend {name!r} is not a registered backend: use {listed}")
    return name


def _refuse_foreign_keys(data: dict, name: str) -> None:
    """A table of another backend, or a key that moved into a backend's table, is an error naming the fix."""
    for other, spec in backends().items():
        if other != name and other in data:
            raise ValueError(f"detect2d.{other} holds options of the {other!r} backend, but detect2d.backend is "
                             f"{name!r}: select that backend (detect2d.backend = \"{other}\") or remove the "
                             f"detect2d.{other} table")
        moved = [key for key in spec.moved_keys if key in data]
        if moved:
            raise ValueError(f"detect2d.{moved[0]} is now detect2d.{other}.{moved[0]} (an option of the {other!r} "
                             f"backend): move {', '.join(moved)} into the detect2d.{other} table")


@cache
def _section_of(spec: Backend) -> type[Detect2DConfig]:
    fields: dict[str, Any] = {
        "backend": (Literal[spec.name], spec.name),
        "nms_iou": (float, Field(spec.nms_iou, ge=0.0, le=1.0)),
    }
    if spec.config_type is not None:
        fields[spec.name] = (spec.config_type, Field(default_factory=spec.config_type,
                                                     description=f"the options of the {spec.name} backend."))
    doc = f"The detect2d section with the {spec.name!r} backend" + (
        f"; its options are the `[detect2d.{spec.name}]` table." if spec.config_type is not None else ".")
    return create_model(f"Detect2DConfig_{spec.name}", __base__=Detect2DConfig, __doc__=doc,
                        __module__=__name__, **fields)


def section_type(name: str) -> type[Detect2DConfig]:
    """The section class of the registered backend ``name``."""
    return _section_of(backends()[name])

