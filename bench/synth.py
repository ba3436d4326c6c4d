"""Synthetic generator throughput: frames/s and per-part timing (one process; run with OMP_NUM_THREADS=1).

Runs the same steps as ``labelfactory.data.synthetic.generate`` (scene sampling, LiDAR, six
camera renders, table/file writing) with a timer around each, into a temporary folder, and
prints a table. Usage: ``OMP_NUM_THREADS=1 python bench/synth.py [--frames 40] [--scenes 4]
[--width 800] [--height 450] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from labelfactory.data.synthetic.assets import SceneAssets
from labelfactory.data.synthetic.cameras import make_rig
from labelfactory.data.synthetic.generator import annotations_of, camera_frame, iter_scenes, lidar_frame
from labelfactory.data.synthetic.render import CameraRenderer
from labelfactory.data.synthetic.scene import simulate
from labelfactory.data.synthetic.writer import NuScenesWriter
from labelfactory.data.synthetic.cli_args import add_smoke_arg, add_synthetic_args


def run(frames: int, scenes: int, width: int, height: int, seed: int, out: Path) -> dict:
    timing: dict[str, float] = defaultdict(float)
    points, objects = [], []

    def timed(part, fn, *args):
        t0 = time.perf_counter()
        result = fn(*args)
        timing[part] += time.perf_counter() - t0
        return result

    start = time.perf_counter()
    rig = make_rig(width, height)
    writer = NuScenesWriter(out, "v1.0-synthetic", seed, rig)
    renderers = [CameraRenderer(cam, seed=k) for k, cam in enumerate(rig.cameras)]
    layouts = iter_scenes(frames, scenes, seed)
    for index in range(scenes):
        _, layout, frame_rngs = timed("scene", next, layouts)
        states = timed("scene", simulate, layout)
        assets = timed("scene", SceneAssets, layout)
        lit = timed("scene", CameraRenderer.lit_ground, layout)
        writer.begin_scene(index, "bench")
        for state, rng in zip(states, frame_rngs):
            pts, counts, parts, ids = timed("lidar", lidar_frame, layout, assets, state, rig, rng)
            images, vis = timed("render", camera_frame, layout, assets, state, rig, renderers, lit, parts, ids)
            timed("write", writer.add_sample, state.index, state.ego2global, pts, images,
                  annotations_of(layout, state, counts, vis))
            points.append(len(pts))
            objects.append(int(state.annotated.sum()))
        writer.end_scene()
    timed("write", writer.finish)
    total = time.perf_counter() - start
    return {"total": total, "timing": dict(timing), "points": points, "objects": objects}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_synthetic_args(ap, frames=40, scenes=4, width=800, height=450)
    add_smoke_arg(ap)
    args = ap.parse_args()
    if args.smoke:
        args.frames, args.scenes, args.width, args.height = 2, 1, 160, 90
    with tempfile.TemporaryDirectory() as tmp:
        r = run(args.frames, args.scenes, args.width, args.height, args.seed, Path(tmp))
    n = args.frames
    print(f"synthetic generator: {n} frames, {args.scenes} scenes, {args.width}x{args.height}, seed {args.seed}")
    print(f"{'metric':<22}{'value':>12}")
    print(f"{'frames/s':<22}{n / r['total']:>12.2f}")
    print(f"{'points/frame':<22}{np.mean(r['points']):>12.0f}")
    print(f"{'objects/frame':<22}{np.mean(r['objects']):>12.1f}")
    print(f"{'part':<22}{'ms/frame':>12}{'share':>8}")
    for part in ("scene", "lidar", "render", "write"):
        t = r["timing"].get(part, 0.0)
        print(f"{part:<22}{1000 * t / n:>12.1f}{t / r['total']:>8.0%}")
    print(f"{'total':<22}{1000 * r['total'] / n:>12.1f}")


if __name__ == "__main__":
    main()
