"""gbs: lift every 2D detection to a 3D box from LiDAR geometry alone (no learned parameters).

One row per proposal (schemas.PROPOSALS): frame, source detection id, camera, class, 2D score,
geometric score, combined score, box and the number of LiDAR points inside. ``gbs.preset``:

* ``fnp``: Find n' Propagate's Greedy Box Seeker, faithful and vectorised
  (:mod:`labelfactory.lifting.gbs_fnp`);
* ``default``: ours - ground-aware, visibility-checked coarse-to-fine search with a heading cue,
  cross-camera merging and low-score boxes for detections without LiDAR support
  (:mod:`labelfactory.lifting.gbs_default`); every detection of a frame is searched in one
  batch (about 2.5x the time of ``fnp``, see ``bench/gbs.py``).

Why version 2: ``docs/decisions/0001-gbs-default-batched-search.md`` (the batched search) and
``0002-ground-cell-sort-key.md``. Why version 3: ``gbs.sweeps`` (default 1) lifts from the
keyframe alone when ``dataset.sweeps`` accumulates past sweeps, which version 2 lifted from (the
measurement: ``docs/real-data.md``, "Sweeps"); with ``dataset.sweeps = 1`` the output is the same.

Size priors come from ``gbs.size_priors`` (common-knowledge figures by default; FnP's nuScenes
means for ``fnp``), then from the run's vocabulary for classes it does not name, never from the
data's unseen classes.
"""

from __future__ import annotations

import pyarrow as pa

from labelfactory.lifting.config import GBSConfig
from labelfactory.lifting.lift import lift_frame
from labelfactory.runtime.stage import FrameContext, Stage
from labelfactory.schemas import PROPOSALS


def run_frame(ctx: FrameContext[GBSConfig]) -> pa.Table:
    frame = ctx.frame
    cfg = ctx.section.with_vocabulary(ctx.split.vocabulary)
    points = frame.with_sweeps(cfg.sweeps).points()
    return lift_frame(points, frame.cameras, ctx.inputs["detect2d"], cfg, lidar2ego=frame.lidar2ego)


STAGE = Stage(name="gbs", version="3", kind="map", config_type=GBSConfig, inputs=("ingest", "detect2d"),
              schema=PROPOSALS, run_frame=run_frame,
              description="3D proposals from 2D detections and LiDAR geometry (Greedy Box Seeker)")
