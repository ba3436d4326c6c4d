"""Plugin stages that exercise the ``scene`` kind (registered through ``LABELFACTORY_STAGE_MODULES``).

``scene_order`` (scene kind, reads ingest): one row per frame of a scene with the frame's position
in the scene's time order, the scene's frame count and the scene's first timestamp, so a test sees
that a task got exactly one whole scene, in order. ``scene_echo`` (map kind, reads scene_order):
copies those rows per frame, so a test sees scene shards feed a frame-group stage. The fault hooks
of tests/distributed wrap them like every registered stage.
"""

from __future__ import annotations

import pyarrow as pa
from pydantic import ConfigDict

from labelfactory.config import Section
from labelfactory.errors import DataError
from labelfactory.runtime.stage import FrameContext, SceneContext, Stage


SCHEMA = pa.schema([
    pa.field("frame_id", pa.string()),
    pa.field("scene_id", pa.string()),
    pa.field("position", pa.int32()),
    pa.field("scene_frames", pa.int32()),
    pa.field("scene_start", pa.int64()),
    pa.field("salt", pa.int32()),
])


class SceneOrderConfig(Section):
    model_config = ConfigDict(extra="forbid")

    salt: int = 0
    fail_scene: str = ""  # a scene id whose task raises a DataError (bad-input path)


class SceneEchoConfig(Section):
    model_config = ConfigDict(extra="forbid")


def run_scene(ctx: SceneContext[SceneOrderConfig]) -> pa.Table:
    if ctx.section.fail_scene and ctx.scene_id == ctx.section.fail_scene:
        raise DataError("this scene is marked bad", where=f"scene {ctx.scene_id}", fix="unset scene_order.fail_scene")
    n = len(ctx.frames)
    return pa.table({
        "frame_id": [f.frame_id for f in ctx.frames],
        "scene_id": [f.scene_id for f in ctx.frames],
        "position": list(range(n)),
        "scene_frames": [n] * n,
        "scene_start": [ctx.frames[0].timestamp] * n,
        "salt": [ctx.section.salt] * n,
    }, schema=SCHEMA)


def run_frame(ctx: FrameContext[SceneEchoConfig]) -> pa.Table:
    return ctx.inputs["scene_order"]


SCENE_ORDER = Stage(name="scene_order", version="1", kind="scene", config_type=SceneOrderConfig,
                    inputs=("ingest",), schema=SCHEMA, run_scene=run_scene, description="test: frames of a scene in order")
SCENE_ECHO = Stage(name="scene_echo", version="1", kind="map", config_type=SceneEchoConfig,
                   inputs=("ingest", "scene_order"), schema=SCHEMA, run_frame=run_frame, description="test: scene rows per frame")

STAGES = (SCENE_ORDER, SCENE_ECHO)
