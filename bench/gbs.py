"""Benchmark of the gbs stage's lifting on one CPU core: detections/s and frames/s.

Frame: the real nuScenes demo keyframe (34,688 returns, 6 cameras) with its 84 GT-derived 2D
boxes (``cam_instances``). Rows, all in the same run:

* ``fnp loop``: FnP's GBS with the per-candidate Python loop of the original code (one
  points-in-box call per candidate box) - the reference shape;
* ``fnp``: the vectorised FnP GBS (all candidates of a detection in one points-in-boxes call,
  candidate generation / projection batched over a camera's detections);
* ``default``: our preset (ground estimation, visibility-checked search, cross-camera merge);
* ``discovery``: class-agnostic multi-scale clustering.

Each row runs the whole frame (camera projections and ground estimation included) ``--repeat``
times and reports the best. Targets (issue): ``fnp`` at least 20x the loop and 500 detections/s.

    OMP_NUM_THREADS=1 .venv/bin/python bench/gbs.py [--data /work/shared/data/real] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

from labelfactory.data.adapters import DatasetConfig, make_adapter  # noqa: E402
from labelfactory.lifting import DiscoveryConfig, GBSConfig, discover_frame, lift_frame  # noqa: E402
from labelfactory.lifting.frustum import camera_view  # noqa: E402
from labelfactory.lifting.gbs_fnp import lift_camera  # noqa: E402
from labelfactory.lifting.lift import DetectionRows  # noqa: E402
from labelfactory.schemas import DETECTIONS_2D  # noqa: E402

DEFAULT_DATA = Path("/work/shared/data/real")


def fnp_frame(points: np.ndarray, cameras, dets: pa.Table, cfg: GBSConfig, loop: bool) -> int:
    """FnP GBS over a frame through the vectorised or the per-candidate search; returns the number
    of proposals (same pre-processing for both)."""
    rows = DetectionRows(dets, cameras, cfg.score_threshold, cfg.nms_2d_iou)
    kept = 0
    for cam, idx in rows.by_camera():
        view = camera_view(points, cam)
        priors = np.array([cfg.prior(c) for c in rows.class_name[idx]], dtype=np.float64)
        kept += sum(r is not None for r in lift_camera(view, rows.rect[idx], priors, cfg.fnp, loop=loop))
    return kept


def best_time(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder holding nuscenes_demo/")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    adapter = make_adapter(DatasetConfig(kind="nuscenes-info", root=str(args.data / "nuscenes_demo")))
    fid = adapter.list_frames()[0]
    frame = adapter.load(fid)
    points = frame.points()
    rows = [{"det_id": f"{fid}:{a['camera']}:{k}", "frame_id": fid, "camera": a["camera"], "x1": a["x1"],
             "y1": a["y1"], "x2": a["x2"], "y2": a["y2"], "class_name": a["class_name"], "score": 1.0,
             "detector": "dataset", "detector_version": "0"} for k, a in enumerate(adapter.annotations_2d(fid))]
    dets = pa.Table.from_pylist(rows, schema=DETECTIONS_2D)
    n = dets.num_rows
    fnp_cfg = GBSConfig(preset="fnp", nms_2d_iou=1.0)

    results = []
    kept_loop = fnp_frame(points, frame.cameras, dets, fnp_cfg, loop=True)
    kept_fast = fnp_frame(points, frame.cameras, dets, fnp_cfg, loop=False)
    if kept_loop != kept_fast:
        print(f"loop and vectorised FnP disagree: {kept_loop} vs {kept_fast} proposals", file=sys.stderr)
        return 1
    t_loop = best_time(lambda: fnp_frame(points, frame.cameras, dets, fnp_cfg, loop=True), max(1, args.repeat // 2))
    results.append(("fnp loop (reference)", t_loop, kept_loop))
    results.append(("fnp (vectorised)", best_time(lambda: fnp_frame(points, frame.cameras, dets, fnp_cfg, loop=False), args.repeat), kept_fast))
    t = best_time(lambda: lift_frame(points, frame.cameras, dets, fnp_cfg), args.repeat)
    results.append(("fnp lift_frame (+ table)", t, lift_frame(points, frame.cameras, dets, fnp_cfg).num_rows))
    cfg = GBSConfig()
    t = best_time(lambda: lift_frame(points, frame.cameras, dets, cfg, lidar2ego=frame.lidar2ego), args.repeat)
    results.append(("default lift_frame", t, lift_frame(points, frame.cameras, dets, cfg, lidar2ego=frame.lidar2ego).num_rows))
    dcfg = DiscoveryConfig()
    t = best_time(lambda: discover_frame(points, frame.cameras, dets, dcfg), args.repeat)
    results.append(("discovery", t, discover_frame(points, frame.cameras, dets, dcfg).num_rows))

    print(f"nuScenes demo keyframe {fid[:8]}: {points.shape[0]} returns, {len(frame.cameras)} cameras, "
          f"{n} detections (cam_instances); one core, best of {args.repeat}")
    print(f"{'method':26s} {'s/frame':>9s} {'frames/s':>9s} {'dets/s':>9s} {'vs loop':>8s} {'proposals':>10s}")
    for name, secs, kept in results:
        print(f"{name:26s} {secs:9.4f} {1.0 / secs:9.1f} {n / secs:9.0f} {t_loop / secs:7.1f}x {kept:10d}")
    fast = results[1][1]
    ok = t_loop / fast >= 20 and n / fast >= 500
    print(f"targets (fnp >= 20x loop and >= 500 dets/s): {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
