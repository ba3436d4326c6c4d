"""The 20 Hz LiDAR sweeps between two 2 Hz keyframes, as real nuScenes records them.

Between keyframes ``k - 1`` and ``k`` (``DT = 0.5 s`` apart) the LiDAR turns :data:`SWEEPS_PER_KEYFRAME`
- 1 more times, at ``t_{k-1} + j * SWEEP_DT`` (``j = 1 .. 9``). At each such time the ego pose is
the scene's own trajectory (:func:`~labelfactory.data.synthetic.scene.ego_pose`) and every actor
sits at its road position interpolated linearly between the two keyframes (a mover drives at a
constant speed within a step; a queued or static one stays), so moving actors are moved in the
sweeps and static ones are not. Each sweep is a fresh :func:`~labelfactory.data.synthetic.lidar.scan`
with its own generator, drawn from ``(seed, scene, k, j)``, so writing the sweeps changes no
keyframe's points. The writer stores them as ``sweeps/LIDAR_TOP/*.pcd.bin`` with
``is_key_frame = false`` ``sample_data`` rows (:meth:`NuScenesWriter.add_sweep`).
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from labelfactory.data.synthetic.assets import SceneAssets
from labelfactory.data.synthetic.cameras import Rig
from labelfactory.data.synthetic.lidar import scan
from labelfactory.data.synthetic.scene import DT, FrameState, SceneLayout, actor_boxes, ego_pose, in_lidar_range

#: LiDAR turns per keyframe interval (20 Hz over 2 Hz), the keyframe's own included.
SWEEPS_PER_KEYFRAME = 10
#: seconds between two sweeps.
SWEEP_DT = DT / SWEEPS_PER_KEYFRAME


def sweep_states(layout: SceneLayout, prev: FrameState,
                 state: FrameState) -> Iterator[tuple[int, float, np.ndarray, np.ndarray]]:
    """``(j, t seconds since the scene start, ego2global (4, 4), GLOBAL actor boxes (N, 7))`` of
    the sweeps between keyframes ``prev`` and ``state`` (``state.index = prev.index + 1``), oldest first."""
    for j in range(1, SWEEPS_PER_KEYFRAME):
        t = prev.index * DT + j * SWEEP_DT
        arc = prev.arc + (j / SWEEPS_PER_KEYFRAME) * (state.arc - prev.arc)
        yield j, t, ego_pose(layout, t), actor_boxes(layout, arc)


def sweep_points(layout: SceneLayout, assets: SceneAssets, rig: Rig, prev: FrameState, state: FrameState,
                 seed: int, scene: int) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """``(j, ego2global (4, 4), points (P, 5) float32 LIDAR frame)`` of each sweep between ``prev``
    and ``state`` (see the module docstring)."""
    for j, _, ego2global, boxes in sweep_states(layout, prev, state):
        parts, _ = assets.place(boxes, in_lidar_range(ego2global, boxes))
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(scene), int(state.index), j]))
        yield j, ego2global, scan(rng, ego2global @ rig.lidar2ego, parts, layout.ground, layout.ground_map).points
