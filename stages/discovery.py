"""discovery: class-agnostic 3D proposals from multi-scale clustering in 2D-box frustums.

OP3Det-style (our reconstruction, :mod:`labelfactory.lifting.discovery`): inside each 2D box's
frustum the non-ground LiDAR returns are clustered at several proximity thresholds (default 0.2,
0.5, 1 and 2 m), each cluster gets a yaw-aligned box (BEV minimum-area rectangle + height
extent) scored by objectness (projected fit to the 2D box, share of the frustum's returns), and
the scales are merged by 3D NMS. No size prior, no class knowledge: an extra proposal source,
measured separately from ``gbs`` (``method = "discovery"``).

Why version 2: ``docs/decisions/0002-ground-cell-sort-key.md``.
"""

from __future__ import annotations

import pyarrow as pa

from labelfactory.lifting.config import DiscoveryConfig
from labelfactory.lifting.discovery import discover_frame
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import PROPOSALS


def run_frame(ctx: FrameContext[DiscoveryConfig]) -> pa.Table:
    frame = ctx.frame
    return discover_frame(frame.with_sweeps(ctx.section.sweeps).points(), frame.cameras, ctx.inputs["detect2d"], ctx.section)


STAGE = Stage(name="discovery", version="2", kind="map", config_type=DiscoveryConfig, inputs=("ingest", "detect2d"),
              schema=PROPOSALS, run_frame=run_frame,
              description="class-agnostic 3D proposals from multi-scale frustum clustering (OP3Det-style)")
