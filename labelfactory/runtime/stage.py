"""The stage contract.

A stage is declared once, in its module under ``stages/``, as a :class:`Stage`:

* **source** stage (ingest, exactly one): ``run_frame`` builds one frame's row of the frame index
  from the dataset adapter; its shards (fixed groups of frames) are the partition of every map stage.
* **map** stages (detect2d, gbs, match, refine, fuse, ...) provide ``run_frame``: a pure function
  from one frame's inputs to a ``pyarrow.Table`` in the stage's schema. The runtime calls ``setup``
  once per shard (load a model, build lookup tables), concatenates the frame tables, writes one
  Parquet shard atomically and records a manifest entry.
* **scene** stages (tracking) provide ``run_scene``: a pure function from all frames of one scene,
  in time order, to one table; one task and one shard per scene.
* **fit** stages (teacher, student) provide ``fit``: read all shards of their inputs and write
  one artifact directory (checkpoints) atomically.

The runtime alone decides what is stale, where it runs and how it is written; stage code never
touches the store, the executor or global state.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Generic, Iterator, Literal, TypeVar

import pyarrow as pa
from pydantic import BaseModel

from labelfactory.data.frame import Frame


StageKind = Literal["source", "map", "scene", "fit"]
#: Kinds whose output is Parquet shards of frames (the others write one artifact).
SHARDED_KINDS: tuple[str, ...] = ("source", "map", "scene")
C = TypeVar("C", bound=BaseModel)


class _RunConfigView:
    """``split``: the run's seen/unseen class split, from ``self.run_config``."""

    run_config: Any

    @property
    def split(self):
        return self.run_config.classes.split_obj()


class _DropCounter:
    """``count_dropped(reason, class_name, n)``: report ``n`` rows of ``class_name`` that the stage
    dropped for ``reason`` (e.g. "nms", "score<0.1"). The runtime sums them over the shard's
    finished frames into the shard's ``labelfactory.dropped`` metadata: ``{reason: {class: n}}``."""

    dropped: Counter

    def count_dropped(self, reason: str, class_name: str, n: int = 1) -> None:
        if n:
            self.dropped[(str(reason), str(class_name))] += int(n)


@dataclass
class FrameContext(_RunConfigView, _DropCounter, Generic[C]):
    """Everything a source or map stage may read for one frame.

    ``section``: the stage's own config section (``[<stage>]``). ``run_config``: the whole run
    config (read-only).
    ``split``: the run's seen/unseen class split. ``frame``: the frame (sensor data loaded lazily
    via ``frame.points()``). ``inputs``: for each upstream sharded stage, that stage's rows of this
    frame (a ``pa.Table``, possibly empty). ``artifacts``: for each upstream *fit* stage, its
    artifact directory. ``state``: whatever ``Stage.setup`` returned for this task.
    ``count_dropped(reason, class_name, n)``: rows dropped on the way, for the shard metadata.
    """

    frame_id: str
    frame: Frame
    section: C
    run_config: Any
    inputs: dict[str, pa.Table]
    artifacts: dict[str, Path]
    state: Any = None
    dropped: Counter = field(default_factory=Counter)


@dataclass
class SceneContext(_RunConfigView, _DropCounter, Generic[C]):
    """Everything a scene stage may read for one scene: ``frames`` in time order (timestamp, then
    frame id), ``inputs`` each upstream sharded stage's rows of all those frames; the rest as in
    :class:`FrameContext`."""

    scene_id: str
    frames: list[Frame]
    section: C
    run_config: Any
    inputs: dict[str, pa.Table]
    artifacts: dict[str, Path]
    state: Any = None
    dropped: Counter = field(default_factory=Counter)


@dataclass
class FitContext(_RunConfigView, Generic[C]):
    """Everything a fit stage may read.

    ``read(stage)`` yields ``(frame, table)`` per frame of an upstream map stage in shard order
    (streaming: one shard in memory at a time); ``frames()`` yields frames. ``out_dir`` is a
    temp directory that becomes the artifact when ``fit`` returns; ``work_dir`` persists across
    crashes (resume checkpoints live there). ``progress(advance, **fields)`` updates the bar.
    """

    section: C
    run_config: Any
    out_dir: Path
    work_dir: Path
    artifacts: dict[str, Path]
    read: Callable[[str], Iterator[tuple[Frame, pa.Table]]]
    frames: Callable[[], Iterator[Frame]]
    progress: Callable[..., None] = lambda *a, **k: None


@dataclass(frozen=True)
class Stage:
    """Declaration of one stage.

    ``name``: unique; also the run sub-directory and the config section. ``version``: bump it
    when behaviour changes (invalidates cached shards). ``inputs``: upstream stage names.
    ``uses``: global config sections folded into this stage's cache key (e.g. ``classes``).
    ``resources``: dask worker resources the stage's tasks need (e.g. ``{"GPU": 1}``);
    ``resources_for(cfg)``: those that depend on the stage's section (a torch stage asks for a GPU
    unless its device is the CPU); a task asks for both (:meth:`resources_of`).
    ``shard_metadata(cfg)``: extra key/values stored in each shard's schema metadata (e.g.
    ``simulated: true`` for simulated detections); what the stage counted with
    ``ctx.count_dropped`` is stored next to them. ``external_inputs(cfg)``: files or folders
    outside the run that the config points at (imported detections, model weights); their
    content fingerprints join the cache key, so replacing a file under the same path recomputes.
    ``reads_adapter(cfg)``: True when the stage's tasks read the dataset adapter itself, not just
    the frame index (detect2d's ``dataset`` backend: the dataset's 2D boxes); each task then carries
    the driver's adapter of its frames (:func:`labelfactory.data.adapters.for_worker`), so no worker
    reads the dataset's index again, and ``setup`` receives it as ``adapter=`` (None where
    ``reads_adapter(cfg)`` is false). The source stage's tasks always read it (:meth:`reads_adapter_of`).
    """

    name: str
    version: str
    kind: StageKind
    config_type: type[BaseModel]
    inputs: tuple[str, ...] = ()
    schema: pa.Schema | None = None
    run_frame: Callable[[FrameContext], pa.Table] | None = None
    run_scene: Callable[[SceneContext], pa.Table] | None = None
    setup: Callable[[BaseModel, Any, dict[str, Path]], Any] | None = None
    fit: Callable[[FitContext], None] | None = None
    uses: tuple[str, ...] = ("classes",)
    resources: dict[str, float] = field(default_factory=dict)
    resources_for: Callable[[BaseModel], dict[str, float]] | None = None
    shard_metadata: Callable[[BaseModel], dict[str, str]] | None = None
    external_inputs: Callable[[BaseModel], list[str]] | None = None
    reads_adapter: Callable[[BaseModel], bool] | None = None
    description: str = ""

    def __post_init__(self) -> None:
        needs = {"source": ("run_frame", "schema"), "map": ("run_frame", "schema"),
                 "scene": ("run_scene", "schema"), "fit": ("fit",)}
        if self.kind not in needs:
            raise TypeError(f"stage {self.name}: unknown kind {self.kind!r} (one of {', '.join(needs)})")
        missing = [a for a in needs[self.kind] if getattr(self, a) is None]
        if missing:
            raise TypeError(f"{self.kind} stage {self.name} needs {' and '.join(missing)}")
        if self.kind == "source" and self.inputs:
            raise TypeError(f"source stage {self.name} reads no other stage")

    def reads_adapter_of(self, cfg: BaseModel) -> bool:
        """Do this stage's tasks under its section ``cfg`` read the dataset adapter?"""
        return self.kind == "source" or (self.reads_adapter is not None and bool(self.reads_adapter(cfg)))

    def resources_of(self, cfg: BaseModel) -> dict[str, float]:
        """The dask worker resources of this stage's tasks under its section ``cfg``."""
        return {**self.resources, **(self.resources_for(cfg) if self.resources_for is not None else {})}

    @property
    def sharded(self) -> bool:
        """Does the stage write Parquet shards of frames (source, map, scene)?"""
        return self.kind in SHARDED_KINDS
