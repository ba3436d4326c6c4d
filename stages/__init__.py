"""One module per pipeline stage; :data:`STAGE_MODULES` lists them in DAG order."""

from __future__ import annotations

import importlib

from labelfactory.runtime.stage import Stage

#: Stage modules in dependency order. Each defines ``STAGE: Stage``.
STAGE_MODULES: tuple[str, ...] = (
    "ingest", "detect2d", "gbs", "discovery", "match", "teacher", "refine", "teacher_heatmaps", "fuse", "student", "predict",
)


def all_stages() -> dict[str, Stage]:
    """Name -> Stage for every registered stage, in DAG order."""
    out: dict[str, Stage] = {}
    for mod in STAGE_MODULES:
        stage = importlib.import_module(f"labelfactory.stages.{mod}").STAGE
        out[stage.name] = stage
    return out
