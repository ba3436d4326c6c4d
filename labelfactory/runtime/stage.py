"""The stage contract.

A stage is declared once, in its module under ``stages/``, as a :class:`Stage`:

* **map** stages (ingest, detect2d, gbs, match, refine, fuse, ...) provide ``run_frame``: a pure
  function from one frame's inputs to a ``pyarrow.Table`` in the stage's schema. The runtime
  groups frames into shards (fixed groups of frames, the same partition for every map stage),
  calls ``setup`` once per shard (load a model, build lookup tables), concatenates the frame
  tables, writes one Parquet shard atomically and records a manifest entry.
* **fit** stages (teacher, student) provide ``fit``: read all shards of their inputs and write
  one artifact directory (checkpoints) atomically.

The runtime alone decides what is stale, where it runs and how it is written; stage code never
touches the store, the executor or global state.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Literal

import pyarrow as pa
from pydantic import BaseModel

from labelfactory.data.frame import Frame


@dataclass
class FrameContext:
    """Everything a map stage may read for one frame.

    ``cfg``: the stage's own config section. ``config``: the whole run config (read-only; use
    ``config.classes`` for the split). ``frame``: the frame (sensor data loaded lazily via
    ``frame.points()``). ``inputs``: for each upstream *map* stage, that stage's rows of this frame
    (a ``pa.Table``, possibly empty). ``artifacts``: for each upstream *fit* stage, its artifact
    directory. ``state``: whatever ``Stage.setup`` returned for this shard.
    """

    frame_id: str
    frame: Frame
    cfg: BaseModel
    config: Any
    inputs: dict[str, pa.Table]
    artifacts: dict[str, Path]
    state: Any = None


@dataclass
class FitContext:
    """Everything a fit stage may read.

    ``read(stage)`` yields ``(frame, table)`` per frame of an upstream map stage in shard order
    (streaming: one shard in memory at a time); ``frames()`` yields frames. ``out_dir`` is a
    temp directory that becomes the artifact when ``fit`` returns; ``work_dir`` persists across
    crashes (resume checkpoints live there). ``progress(advance, **fields)`` updates the bar.
    """

    cfg: BaseModel
    config: Any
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
    ``resources``: dask worker resources the stage's tasks need (e.g. ``{"GPU": 1}``).
    ``shard_metadata(cfg)``: extra key/values stored in each shard's schema metadata (e.g.
    ``simulated: true`` for simulated detections). ``external_inputs(cfg)``: files or folders
    outside the run that the config points at (imported detections, model weights); their
    content fingerprints join the cache key, so replacing a file under the same path recomputes.
    """

    name: str
    version: str
    kind: Literal["map", "fit"]
    config_type: type[BaseModel]
    inputs: tuple[str, ...] = ()
    schema: pa.Schema | None = None
    run_frame: Callable[[FrameContext], pa.Table] | None = None
    setup: Callable[[BaseModel, Any, dict[str, Path]], Any] | None = None
    fit: Callable[[FitContext], None] | None = None
    uses: tuple[str, ...] = ("classes",)
    resources: dict[str, float] = field(default_factory=dict)
    shard_metadata: Callable[[BaseModel], dict[str, str]] | None = None
    external_inputs: Callable[[BaseModel], list[str]] | None = None
    description: str = ""

    def __post_init__(self) -> None:
        if self.kind == "map" and (self.run_frame is None or self.schema is None):
            raise TypeError(f"map stage {self.name} needs run_frame and schema")
        if self.kind == "fit" and self.fit is None:
            raise TypeError(f"fit stage {self.name} needs fit")
