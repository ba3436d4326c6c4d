"""track: the final label pool — the fused pool refined over whole scenes (scene kind).

Per scene (frames in time order), the fused pool's pseudo labels are associated into tracks in the
global frame, refined per track (one size per rigid object, heading from motion, one world box for
static objects, smoothed centres, velocity) and completed in gap frames with LiDAR support; flicker
(tracks seen once with a low score) is dropped. The algorithm lives in :mod:`labelfactory.tracking`
(:func:`labelfactory.tracking.scene.track_scene`). Seen GT rows pass through unchanged. A scene of
one frame (KITTI object frames: no sequences) passes through unchanged; the first such scene of a
process logs one line saying so.

It reads ``fuse``; the student trains on its rows (``student.labels = "pool"``: the pseudo labels
with their track velocities), and ``report pool`` compares the two (column ``fused`` vs ``pool``).
"""

from __future__ import annotations

import logging

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.config import Section
from labelfactory.runtime.stage import SceneContext, Stage
from labelfactory.schemas import TRACKED_LABELS
from labelfactory.schemas.codecs import LABELS_CODEC
from labelfactory.tracking.association import AssociationConfig
from labelfactory.tracking.codec import TRACKED_LABELS_CODEC
from labelfactory.tracking.recall import RecallConfig
from labelfactory.tracking.refinement import RefinementConfig
from labelfactory.tracking.scene import SceneFrames, track_scene
from labelfactory.tracking.world import lidar2global

log = logging.getLogger(__name__)
_NOTED: set[str] = set()


class TrackConfig(Section):
    """``association``: gates and hysteresis; ``refinement``: the moving/static speed threshold;
    ``recall``: gap filling, flicker and track scores. ``enabled=false`` passes every row through."""

    #: track the fused pool over scenes; false passes every row through untracked.
    enabled: bool = True
    association: AssociationConfig = AssociationConfig()
    refinement: RefinementConfig = RefinementConfig()
    recall: RecallConfig = RecallConfig()


def passthrough(fuse: pa.Table) -> pa.Table:
    """The fused rows unchanged, untracked (``track_id`` '', ``track_changed`` [])."""
    n = fuse.num_rows
    return (fuse.select(TRACKED_LABELS.names[:-2])
            .append_column(TRACKED_LABELS.field("track_id"), pa.array([""] * n, pa.string()))
            .append_column(TRACKED_LABELS.field("track_changed"), pa.array([[]] * n, pa.list_(pa.string())))
            .cast(TRACKED_LABELS))


def track_run_scene(ctx: SceneContext[TrackConfig]) -> pa.Table:
    fuse = ctx.inputs["fuse"]
    if len(ctx.frames) < 2 or not ctx.section.enabled:
        if len(ctx.frames) < 2 and "one-frame" not in _NOTED:
            _NOTED.add("one-frame")
            log.warning("track: scenes of one frame (no sequence, e.g. KITTI object frames) are passed through unchanged")
        return passthrough(fuse)
    rows = LABELS_CODEC.decode(fuse, where=f"fuse rows of scene {ctx.scene_id}")
    is_gt = np.array([s == "gt" for s in rows.sources], dtype=bool)
    frames = ctx.frames
    scene = SceneFrames(
        frame_ids=[f.frame_id for f in frames],
        times=np.array([(f.timestamp - frames[0].timestamp) * 1e-6 for f in frames], dtype=np.float64),
        poses=np.stack([lidar2global(f.ego2global, f.lidar2ego) for f in frames]),
        points=lambda k: frames[k].points(),
    )
    cfg = ctx.section
    tracked, stats = track_scene(scene, rows[~is_gt], rows[is_gt], ctx.scene_id, cfg.association, cfg.refinement,
                                 cfg.recall)
    if stats.flicker_dropped:
        log.info("track: scene %s: %d flicker track(s) dropped (%s)", ctx.scene_id, stats.flicker_dropped,
                 ", ".join(stats.dropped_ids))
    gt = passthrough(fuse.filter(pc.equal(fuse["source"], "gt")))
    out = TRACKED_LABELS_CODEC.encode(tracked)
    order = {f: k for k, f in enumerate(scene.frame_ids)}
    table = pa.concat_tables([gt, out])
    keys = np.array([order[f] for f in table["frame_id"].to_pylist()], dtype=np.int64)
    return table.take(pa.array(np.argsort(keys, kind="stable")))


STAGE = Stage(
    name="track",
    version="5",
    kind="scene",
    config_type=TrackConfig,
    inputs=("ingest", "fuse"),
    schema=TRACKED_LABELS,
    run_scene=track_run_scene,
    description="offboard temporal refinement of the fused pool over whole scenes -> the final pool",
)
