"""Benchmark of the gbs stage's lifting on one CPU core: detections/s and frames/s.

Frame: the real nuScenes demo keyframe (34,688 returns, 6 cameras) with its 84 GT-derived 2D
boxes (``cam_instances``). Rows, all in the same run:

* ``fnp loop``: FnP's GBS with the per-candidate Python loop of the original code (one
  points-in-box call per candidate box) - the reference shape;
* ``fnp``: the vectorised FnP GBS (all candidates of a detection in one points-in-boxes call,
  candidate generation / projection batched over a camera's detections), alone and as
  ``lift_frame`` (+ the proposals table);
* ``default``: our preset (ground estimation, visibility-checked search batched over the frame,
  cross-camera merge), ``lift_frame``;
* ``discovery``: class-agnostic multi-scale clustering.

Each row runs the whole frame (camera projections and ground estimation included). The rows are
timed in interleaved rounds (every round runs every row once, so load on a shared machine hits
all of them alike) and the best of ``--repeat`` rounds is reported, with its ratio to the loop
and to the vectorised FnP of the same run. Targets (issue): ``fnp`` at least 20x the loop and 500
detections/s; ``default`` about GBS speed (0.06 s per frame, ~2x ``fnp``).

    OMP_NUM_THREADS=1 .venv/bin/python bench/gbs.py [--data DIR] [--repeat 7]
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
from labelfactory.lifting.frustum import camera_view, point_columns  # noqa: E402
from labelfactory.lifting.gbs_fnp import lift_camera  # noqa: E402
from labelfactory.lifting.lift import DetectionRows  # noqa: E402
from labelfactory.schemas import DETECTIONS_2D  # noqa: E402

#: The real frames shared next to the checkout (``<repo>/../shared/data/real``); ``--data`` overrides it.
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
#: The fixture copy in the checkout (``--smoke``).
SMOKE_DATA = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "real"


def fnp_frame(points: np.ndarray, cameras, dets: pa.Table, cfg: GBSConfig, loop: bool) -> int:
    """FnP GBS over a frame through the vectorised or the per-candidate search; returns the number
    of proposals (same pre-processing for both)."""
    rows = DetectionRows(dets, cameras, cfg.score_threshold, cfg.nms_2d_iou)
    pts = np.ascontiguousarray(points[:, :3], dtype=np.float64)
    columns = point_columns(pts)
    kept = 0
    for cam, idx in rows.by_camera():
        view = camera_view(pts, cam, columns=columns)
        priors = np.array([cfg.prior(c) for c in rows.class_name[idx]], dtype=np.float64)
        kept += sum(r is not None for r in lift_camera(view, rows.rect[idx], priors, cfg.fnp, loop=loop))
    return kept


def interleaved_best(fns: dict[str, callable], repeat: int, slow: set[str]) -> dict[str, float]:
    """Best wall time (s) of every function over ``repeat`` interleaved rounds; the ``slow`` ones
    run in every other round only."""
    best = {name: np.inf for name in fns}
    for r in range(repeat):
        for name, fn in fns.items():
            if name in slow and r % 2:
                continue
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder holding nuscenes_demo/")
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--smoke", action="store_true", help="the small fixture copy, one round: the script runs end to end (CI), no timing worth reading")
    args = parser.parse_args()
    if args.smoke:
        args.data, args.repeat = SMOKE_DATA, 1
    if not (args.data / "nuscenes_demo").is_dir():
        parser.error(f"{args.data} holds no nuscenes_demo/: pass --data DIR, the folder holding nuscenes_demo/ "
                     "(tests/fixtures/real is a smaller copy: no SAM3, two KITTI frames)")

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
    cfg = GBSConfig()
    dcfg = DiscoveryConfig()

    kept_loop = fnp_frame(points, frame.cameras, dets, fnp_cfg, loop=True)
    kept_fast = fnp_frame(points, frame.cameras, dets, fnp_cfg, loop=False)
    if kept_loop != kept_fast:
        print(f"loop and vectorised FnP disagree: {kept_loop} vs {kept_fast} proposals", file=sys.stderr)
        return 1
    fns = {
        "fnp loop (reference)": lambda: fnp_frame(points, frame.cameras, dets, fnp_cfg, loop=True),
        "fnp (vectorised)": lambda: fnp_frame(points, frame.cameras, dets, fnp_cfg, loop=False),
        "fnp lift_frame (+ table)": lambda: lift_frame(points, frame.cameras, dets, fnp_cfg),
        "default lift_frame": lambda: lift_frame(points, frame.cameras, dets, cfg, lidar2ego=frame.lidar2ego),
        "discovery": lambda: discover_frame(points, frame.cameras, dets, dcfg),
    }
    kept = {
        "fnp loop (reference)": kept_loop,
        "fnp (vectorised)": kept_fast,
        "fnp lift_frame (+ table)": lift_frame(points, frame.cameras, dets, fnp_cfg).num_rows,
        "default lift_frame": lift_frame(points, frame.cameras, dets, cfg, lidar2ego=frame.lidar2ego).num_rows,
        "discovery": discover_frame(points, frame.cameras, dets, dcfg).num_rows,
    }
    best = interleaved_best(fns, args.repeat, slow={"fnp loop (reference)"})
    t_loop, t_fnp = best["fnp loop (reference)"], best["fnp lift_frame (+ table)"]

    print(f"nuScenes demo keyframe {fid[:8]}: {points.shape[0]} returns, {len(frame.cameras)} cameras, "
          f"{n} detections (cam_instances); one core, best of {args.repeat} interleaved rounds")
    print()
    print("| method | s/frame | frames/s | dets/s | vs loop | vs fnp | proposals |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, secs in best.items():
        print(f"| {name} | {secs:.4f} | {1.0 / secs:.1f} | {n / secs:.0f} | {t_loop / secs:.1f}x | "
              f"{secs / t_fnp:.2f} | {kept[name]} |")
    print()
    fast = best["fnp (vectorised)"]
    ok = t_loop / fast >= 20 and n / fast >= 500
    print(f"fnp targets (>= 20x loop and >= 500 dets/s): {'met' if ok else 'NOT met'}")
    d = best["default lift_frame"]
    print(f"default: {d:.3f} s/frame = {d / t_fnp:.2f}x fnp lift_frame "
          f"(target 0.06 s/frame, the issue's GBS speed): {'met' if d <= 0.06 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
