"""Dataset kinds: the ``[dataset]`` config section, the adapter protocol, the registry and the factory.

An adapter turns one dataset layout into :class:`~labelfactory.data.frame.Frame` objects in the
box convention of :mod:`labelfactory.geometry.boxes`. Adapters are cheap to construct (tables
and index files only; sensor files are touched lazily) and picklable, so every dask worker can
build its own from the dataset config. A kind whose index should be read once, by the driver
(nuscenes-info: a pickle), offers ``for_frames(frame_ids)``: the adapter restricted to those frames,
pickling as their parsed records; a task of a stage that reads the adapter (the source stage,
detect2d's ``dataset`` backend: ``Stage.reads_adapter``) carries it (:func:`for_worker`).

Extension by registration: a module of :mod:`labelfactory.data` that defines
``ADAPTER = AdapterKind(kind, config_type, build, categories)`` is a dataset kind. Its
``config_type`` subclasses :class:`DatasetConfig` with ``kind: Literal["<kind>"]`` plus the keys
only that kind reads; ``[dataset] kind = "<kind>"`` selects it, and a key of another kind is an
error naming ``dataset.<key>``. Adding a dataset is one new module (plus its tests).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Protocol, runtime_checkable

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from labelfactory.classes import DEFAULT_VOCABULARY, CategoryMap, Vocabulary
from labelfactory.data.frame import Frame
from labelfactory.data.lidar import DEFAULT_MAX_RANGE
from labelfactory.errors import ConfigError
from labelfactory.registry import registered

#: the kind of a ``[dataset]`` section that names none.
DEFAULT_KIND = "synthetic"
#: keys the cache key of every kind carries, with these values when the kind has no such field,
#: so a dataset's cache key does not depend on which kind declares ``version``/``info_file``/``synth``.
CACHE_KEY_DEFAULTS: dict[str, Any] = {"version": "v1.0-mini", "info_file": "", "synth": {}}


class DatasetConfig(BaseModel):
    """The ``[dataset]`` section: the keys every kind has. Each kind subclasses it.

    ``DatasetConfig(kind="kitti", root=...)`` (and validating a dict against this class) builds
    the registered kind's own config; an unknown ``kind`` or a key the kind does not have is a
    validation error naming the key.
    """

    model_config = ConfigDict(extra="forbid")

    #: the dataset layout: a registered kind (synthetic, nuscenes, nuscenes-info, kitti, folder); it decides
    #: the other keys.
    kind: str = DEFAULT_KIND
    #: dataset root; what it holds is the kind's layout (see the adapter's module docstring).
    root: str = "data/synthetic"
    #: camera names to keep, in this order; empty = all cameras of the dataset.
    cameras: list[str] = []
    #: keep only the first ``max_frames`` frames (in list order); 0 = all.
    max_frames: int = Field(default=0, ge=0)
    #: metres from the LiDAR; a point farther away is a corrupt return, dropped (and counted) when
    #: read. Left out of the cache key at its default.
    max_range: float = Field(default=DEFAULT_MAX_RANGE, gt=0, exclude_if=lambda v: v == DEFAULT_MAX_RANGE)
    #: LiDAR sweeps per frame: the keyframe plus up to ``sweeps - 1`` past sweeps, motion-compensated
    #: into its lidar frame with a time lag (:mod:`labelfactory.data.sweeps`); kinds with past sweeps
    #: only (nuscenes, nuscenes-info, synthetic). Left out of the cache key at its default.
    sweeps: int = Field(default=1, ge=1, exclude_if=lambda v: v == 1)

    def __new__(cls, *args: Any, **data: Any):
        if cls is DatasetConfig:
            spec = adapter_kinds().get(data.get("kind", DEFAULT_KIND))
            if spec is not None:
                return spec.config_type(**data)
        return super().__new__(cls)

    @model_validator(mode="wrap")
    @classmethod
    def _dispatch_on_kind(cls, data: Any, handler):
        if cls is not DatasetConfig:
            return handler(data)
        if isinstance(data, DatasetConfig):
            return data
        if not isinstance(data, dict):
            return handler(data)
        kinds = adapter_kinds()
        kind = data.get("kind", DEFAULT_KIND)
        if kind not in kinds:
            _kind_model(tuple(kinds)).model_validate({"kind": kind})  # raises, naming ``kind``
        return kinds[kind].config_type.model_validate(data)

    def hash_view(self) -> dict:
        """The section as stage cache keys hash it: the kind's fields over :data:`CACHE_KEY_DEFAULTS`."""
        return CACHE_KEY_DEFAULTS | self.model_dump(mode="json")


@runtime_checkable
class Adapter(Protocol):
    """What the runtime needs from a dataset."""

    name: str

    def list_frames(self) -> list[str]:
        """Frame ids in a deterministic order (scene, then timestamp)."""
        ...

    def fingerprint(self, frame_id: str) -> str:
        """sha256 hex of everything :meth:`load` reads for the frame (records + file stats)."""
        ...

    def load(self, frame_id: str) -> Frame:
        """The frame; raises :class:`~labelfactory.errors.DataError` naming the file and the fix."""
        ...

    def annotations_2d(self, frame_id: str) -> list[dict]:
        """Dataset-provided 2D boxes: dicts with ``camera, x1, y1, x2, y2`` (pixels), ``class_name``."""
        ...


@dataclass(frozen=True)
class AdapterKind:
    """One registered dataset kind.

    ``config_type``: its :class:`DatasetConfig` subclass (``kind`` a one-value Literal).
    ``build(cfg)``: the adapter for a validated config. ``categories``: how its category names
    become detection classes. ``pickled_index(cfg)``: for a kind whose index is a Python pickle
    (nuscenes-info), the path of that file: building the adapter unpickles it, so read-only
    commands judge the source stage by its records while the file is older than them.
    """

    kind: str
    config_type: type[DatasetConfig]
    build: Callable[[Any], Adapter]
    categories: CategoryMap
    pickled_index: Callable[[Any], Path] | None = None


def adapter_kinds() -> dict[str, AdapterKind]:
    """kind -> :class:`AdapterKind` for every ``ADAPTER`` defined in a module of :mod:`labelfactory.data`."""
    return registered("labelfactory.data", "ADAPTER", AdapterKind, "kind")


_KIND_MODELS: dict[tuple[str, ...], type[BaseModel]] = {}


def _kind_model(kinds: tuple[str, ...]) -> type[BaseModel]:
    if kinds not in _KIND_MODELS:
        _KIND_MODELS[kinds] = create_model("DatasetKind", kind=(Literal[kinds], ...))
    return _KIND_MODELS[kinds]


def pickled_index(cfg: DatasetConfig) -> Path | None:
    """The pickle that building ``cfg``'s adapter would unpickle (:attr:`AdapterKind.pickled_index`), or None."""
    find = adapter_kinds()[cfg.kind].pickled_index
    return None if find is None else find(cfg)


def for_worker(adapter: Adapter, frame_ids: list[str]) -> Adapter | None:
    """What a task over ``frame_ids`` that reads the adapter carries to its worker: ``adapter.for_frames(frame_ids)``
    where the kind offers it (the worker then reads no dataset index), else None (the worker builds
    its own adapter from the config)."""
    restrict = getattr(adapter, "for_frames", None)
    return None if restrict is None else restrict(list(frame_ids))


def make_adapter(cfg: DatasetConfig, vocabulary: Vocabulary | None = None) -> Adapter:
    """Build the adapter of ``cfg.kind`` (a validated config of a registered kind), its categories
    mapped into ``vocabulary`` (None: the nuScenes vocabulary). An adapter maps into another
    vocabulary through its ``for_vocabulary(vocabulary)``; a kind without one is refused with it."""
    adapter = adapter_kinds()[cfg.kind].build(cfg)
    if getattr(adapter, "sweeps", 1) != cfg.sweeps:
        raise ConfigError(f"dataset kind {cfg.kind!r} has no past LiDAR sweeps (dataset.sweeps = {cfg.sweeps})",
                          where="dataset.sweeps", fix="set dataset.sweeps = 1, or use a kind with sweeps (nuscenes, "
                                                      "nuscenes-info, synthetic)")
    if vocabulary is None or vocabulary.name == DEFAULT_VOCABULARY:
        return adapter
    remap = getattr(adapter, "for_vocabulary", None)
    if remap is None:
        raise ConfigError(f"dataset kind {cfg.kind!r} maps its categories into the {DEFAULT_VOCABULARY} vocabulary only, "
                          f"not into {vocabulary.name!r}", where="classes.vocabulary",
                          fix=f"use classes.vocabulary = \"{DEFAULT_VOCABULARY}\" with this dataset, or a dataset kind that "
                              "maps into other vocabularies (kitti)")
    return remap(vocabulary)
