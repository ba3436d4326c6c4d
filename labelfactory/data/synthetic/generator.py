"""The generation loop: scenes -> keyframes -> LiDAR sweep + six images + annotations -> tables."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from labelfactory.classes import CLASSES
from labelfactory.data.synthetic.assets import SceneAssets
from labelfactory.data.synthetic.cameras import Rig, make_rig
from labelfactory.data.synthetic.lidar import Parts, scan
from labelfactory.data.synthetic.render import CameraRenderer
from labelfactory.data.synthetic.scene import FrameState, SceneLayout, sample_scene, simulate
from labelfactory.data.synthetic.sweeps import sweep_points
from labelfactory.data.synthetic.writer import NuScenesWriter
from labelfactory.errors import ConfigError

_VEHICLES = {"car", "truck", "bus", "trailer", "construction_vehicle"}
#: Image sizes accepted by :func:`generate`, pixels.
MIN_IMAGE, MAX_IMAGE = 32, 4096
#: Longest scene, keyframes (200 s; nuScenes scenes are 20 s = 40 keyframes).
MAX_FRAMES_PER_SCENE = 400


def _attribute(name: str, zone: str, rider: bool, moving: bool) -> str | None:
    """nuScenes attribute name of an actor in one frame (None for cones and barriers)."""
    if name in _VEHICLES:
        return "vehicle.moving" if moving else "vehicle.stopped" if zone == "lane" else "vehicle.parked"
    if name in ("bicycle", "motorcycle"):
        return "cycle.with_rider" if rider else "cycle.without_rider"
    if name == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return None


def frames_per_scene(frames: int, scenes: int) -> list[int]:
    """Split ``frames`` keyframes over ``scenes`` as evenly as possible (earlier scenes get the rest)."""
    return [frames // scenes + (i < frames % scenes) for i in range(scenes)]


def _check(frames: int, scenes: int, width: int, height: int, version: str) -> None:
    def bad(key: str, message: str, fix: str) -> ConfigError:
        return ConfigError(message, where=f"synthetic.generate({key})", fix=fix)

    if int(scenes) < 1:
        raise bad("scenes", f"scenes must be >= 1, got {scenes}", "ask for at least one scene")
    if int(frames) < int(scenes):
        raise bad("frames", f"frames ({frames}) must be >= scenes ({scenes}): every scene needs a keyframe",
                  "ask for more frames or fewer scenes")
    if -(-int(frames) // int(scenes)) > MAX_FRAMES_PER_SCENE:
        raise bad("frames", f"{frames} frames in {scenes} scene(s) exceed {MAX_FRAMES_PER_SCENE} keyframes per scene",
                  f"ask for at least {-(-int(frames) // MAX_FRAMES_PER_SCENE)} scenes")
    for key, value in (("width", width), ("height", height)):
        if not MIN_IMAGE <= int(value) <= MAX_IMAGE:
            raise bad(key, f"image {key} must be in [{MIN_IMAGE}, {MAX_IMAGE}] pixels, got {value}",
                      "use e.g. --width 800 --height 450")
    if not str(version).startswith("v1.0-"):
        raise bad("version", f"version must look like 'v1.0-<name>', got {version!r}",
                  "use e.g. v1.0-synthetic (the nuScenes adapter looks for v1.0-* folders)")


def lidar_frame(layout: SceneLayout, assets: SceneAssets, state: FrameState, rig: Rig, rng: np.random.Generator):
    """The frame's sweep: points (P, 5) LIDAR frame, per-actor return counts (N,), and the GLOBAL
    parts (with their ids) the cameras render."""
    parts, part_ids = assets.place(state.boxes, state.annotated)
    sweep = scan(rng, state.ego2global @ rig.lidar2ego, parts, layout.ground, layout.ground_map)
    counts = np.bincount(sweep.owner[sweep.owner >= 0], minlength=len(layout.actors))
    return sweep.points, counts, parts, part_ids


def camera_frame(layout: SceneLayout, assets: SceneAssets, state: FrameState, rig: Rig,
                 renderers: list[CameraRenderer], lit_ground: np.ndarray, parts: Parts, part_ids: np.ndarray):
    """The six images {channel: BGR uint8} and per-actor visibility (N,) in [0, 1] (visible /
    silhouette pixels over all cameras; 0 when no camera sees the actor)."""
    n = len(layout.actors)
    plane = layout.ground.plane_near(state.ego2global[:2, 3])
    images, visible, silhouette = {}, np.zeros(n), np.zeros(n)
    boxes = state.boxes[state.annotated]
    for renderer, cam in zip(renderers, rig.cameras):
        out = renderer.render(layout, assets, lit_ground, state.ego2global @ cam.cam2ego, plane, parts, part_ids, boxes, n)
        images[cam.channel] = out.image
        visible += out.visible
        silhouette += out.silhouette
    visibility = np.divide(visible, silhouette, out=np.zeros(n), where=silhouette > 0)
    return images, np.clip(visibility, 0.0, 1.0)


def annotations_of(layout: SceneLayout, state: FrameState, counts: np.ndarray, visibility: np.ndarray) -> list[dict]:
    """Writer records of the frame's annotated actors (see :meth:`NuScenesWriter.add_sample`)."""
    a = layout.actors
    return [
        {"actor": int(i), "cls": int(a.cls[i]), "box": state.boxes[i], "num_lidar_pts": int(counts[i]),
         "visibility": float(visibility[i]),
         "attribute": _attribute(CLASSES[a.cls[i]], a.zone[i], bool(a.rider[i]), bool(state.moving[i]))}
        for i in np.flatnonzero(state.annotated)
    ]


def scene_description(layout: SceneLayout, seed: int) -> str:
    k = layout.road.curvature
    road = "straight road" if k == 0 else f"curve of radius {abs(1 / k):.0f} m"
    return f"synthetic seed {seed}: {road}, ego {layout.ego_speed:.1f} m/s, {len(layout.actors)} objects"


def iter_scenes(frames: int, scenes: int, seed: int) -> Iterator[tuple[int, SceneLayout, list[np.random.Generator]]]:
    """``(scene index, layout, one generator per keyframe)`` of every scene, exactly as
    :func:`generate` draws them (so tests can inspect the world a dataset was made from)."""
    counts = frames_per_scene(int(frames), int(scenes))
    for index, (n_frames, scene_seed) in enumerate(zip(counts, np.random.SeedSequence(int(seed)).spawn(int(scenes)))):
        layout_seed, *frame_seeds = scene_seed.spawn(n_frames + 1)
        layout = sample_scene(np.random.default_rng(layout_seed), n_frames)
        yield index, layout, [np.random.default_rng(f) for f in frame_seeds]


def generate(out_dir: str | Path, frames: int = 40, scenes: int = 4, seed: int = 0, width: int = 800,
             height: int = 450, version: str = "v1.0-synthetic",
             progress: Callable[[int], None] | None = None, lidar_sweeps: bool = False) -> Path:
    """Write a synthetic dataset in the official nuScenes v1.0 layout under ``out_dir``; returns it.

    ``frames`` keyframes (2 Hz) split over ``scenes`` scenes; images ``width`` x ``height``
    pixels (intrinsics scaled from nuScenes' 1600x900). Deterministic: the same arguments give
    byte-identical tables, point files and images. ``progress(n)`` is called with ``n = 1``
    after each frame. Raises :class:`~labelfactory.errors.ConfigError` on bad arguments.
    Layout: ``<out_dir>/<version>/*.json``, ``samples/LIDAR_TOP/*.pcd.bin`` (float32 x 5:
    x, y, z, intensity, ring; LIDAR frame), ``samples/CAM_*/*.jpg``. ``lidar_sweeps``: also the 9
    non-keyframe 20 Hz LiDAR sweeps between consecutive keyframes of a scene, moving actors moved
    (``sweeps/LIDAR_TOP/*.pcd.bin``, :mod:`labelfactory.data.synthetic.sweeps`); off, the dataset is
    the same byte for byte as without the option.
    """
    _check(frames, scenes, width, height, version)
    out = Path(out_dir)
    rig = make_rig(int(width), int(height))
    writer = NuScenesWriter(out, version, seed, rig)
    renderers = [CameraRenderer(cam, seed=k) for k, cam in enumerate(rig.cameras)]
    for index, layout, frame_rngs in iter_scenes(frames, scenes, seed):
        assets = SceneAssets(layout)
        lit_ground = CameraRenderer.lit_ground(layout)
        writer.begin_scene(index, scene_description(layout, seed))
        prev = None
        for state, rng in zip(simulate(layout), frame_rngs):
            if lidar_sweeps and prev is not None:
                for j, pose, sweep in sweep_points(layout, assets, rig, prev, state, seed, index):
                    writer.add_sweep(state.index, j, pose, sweep)
            prev = state
            points, counts, parts, part_ids = lidar_frame(layout, assets, state, rig, rng)
            images, visibility = camera_frame(layout, assets, state, rig, renderers, lit_ground, parts, part_ids)
            annotations = annotations_of(layout, state, counts, visibility)
            writer.add_sample(state.index, state.ego2global, points, images, annotations)
            if progress is not None:
                progress(1)
        writer.end_scene()
    writer.finish()
    return out
