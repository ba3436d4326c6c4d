"""Peak memory of GBS lifting vs the number of 2D detections in one frame.

Frame: the real nuScenes demo keyframe shipped in ``tests/fixtures/real/nuscenes_demo`` (34,688
returns). Its GT-derived 2D boxes (``cam_instances``) are repeated with a seeded pixel jitter
until a frame holds ``--boxes`` detections (all on their own cameras), and ``lift_frame`` (the
default preset: evidence, batched search, cross-camera merge, proposals table) runs once in a
**fresh** Python process per count; the parent reads that child's peak RSS from ``os.wait4``.
Rows: boxes, seconds, peak RSS, and the RSS the lifting added over the child's baseline (frame
and detections loaded). Beyond one full chunk (:data:`labelfactory.lifting.lift.CHUNK_DETECTIONS`
boxes) the search's working memory stays put; what still grows is what is kept per detection
(its evidence, result and output row). Verdict: that marginal growth from one chunk to the
largest count at most ``--max-marginal`` MiB per 1,000 boxes (one batch per frame: about 170).

    OMP_NUM_THREADS=1 .venv/bin/python bench/gbs_memory.py [--boxes 100 1000 4000] [--preset default]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "tests" / "fixtures" / "real" / "nuscenes_demo"


def _detections(n: int, seed: int = 0):
    """The demo frame, its points and ``n`` jittered copies of its 2D GT boxes as detect2d rows."""
    import numpy as np
    import pyarrow as pa

    from labelfactory.data.adapters import DatasetConfig, make_adapter
    from labelfactory.schemas import DETECTIONS_2D

    adapter = make_adapter(DatasetConfig(kind="nuscenes-info", root=str(DEMO)))
    fid = adapter.list_frames()[0]
    frame = adapter.load(fid)
    base = adapter.annotations_2d(fid)
    size = {c.name: (c.width, c.height) for c in frame.cameras}
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n):
        a = base[k % len(base)]
        w, h = size[a["camera"]]
        jitter = rng.normal(0.0, 4.0, 4) if k >= len(base) else np.zeros(4)
        x1, y1 = float(np.clip(a["x1"] + jitter[0], 0, w - 2)), float(np.clip(a["y1"] + jitter[1], 0, h - 2))
        x2, y2 = float(np.clip(a["x2"] + jitter[2], x1 + 1, w)), float(np.clip(a["y2"] + jitter[3], y1 + 1, h))
        rows.append({"det_id": f"{fid}:{a['camera']}:{k}", "frame_id": fid, "camera": a["camera"], "x1": x1, "y1": y1,
                     "x2": x2, "y2": y2, "class_name": a["class_name"], "score": float(rng.uniform(0.3, 1.0)),
                     "detector": "bench", "detector_version": "0"})
    return frame, frame.points(), pa.Table.from_pylist(rows, schema=DETECTIONS_2D)


def child(n: int, preset: str) -> None:
    """Lift one frame of ``n`` detections in this process; print one JSON line."""
    from labelfactory.lifting import GBSConfig, lift_frame

    frame, points, dets = _detections(n)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    out = lift_frame(points, frame.cameras, dets, GBSConfig(preset=preset, nms_2d_iou=1.0), lidar2ego=frame.lidar2ego)
    print(json.dumps({"boxes": n, "seconds": time.perf_counter() - t0, "base_kib": base, "proposals": out.num_rows}))


def measure(n: int, preset: str) -> dict:
    proc = subprocess.Popen([sys.executable, __file__, "--child", str(n), "--preset", preset], stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise SystemExit(f"child with {n} boxes failed (status {status})")
    row = json.loads(out.strip().splitlines()[-1])
    row["peak_kib"] = usage.ru_maxrss
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--boxes", type=int, nargs="+", default=[100, 4000])
    parser.add_argument("--preset", default="default", choices=["default", "fnp"])
    parser.add_argument("--max-marginal", type=float, default=20.0, help="MiB per 1,000 boxes beyond one chunk")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, args.preset)
        return 0
    from labelfactory.lifting.lift import CHUNK_DETECTIONS

    rows = [measure(n, args.preset) for n in sorted(set(args.boxes) | {CHUNK_DETECTIONS})]
    print(f"GBS ({args.preset}) peak memory, one frame, chunks of {CHUNK_DETECTIONS} detections")
    print(f"{'boxes':>7} {'proposals':>9} {'seconds':>8} {'peak MiB':>9} {'added MiB':>10} {'MiB/1k boxes':>13}")
    for r in rows:
        added = (r["peak_kib"] - r["base_kib"]) / 1024.0
        r["added_mib"] = added
        print(f"{r['boxes']:>7} {r['proposals']:>9} {r['seconds']:>8.2f} {r['peak_kib'] / 1024.0:>9.0f} {added:>10.0f} "
              f"{1000.0 * added / r['boxes']:>13.1f}")
    chunk = next(r for r in rows if r["boxes"] == CHUNK_DETECTIONS)
    largest = rows[-1]
    extra = max(largest["boxes"] - chunk["boxes"], 1)
    marginal = 1000.0 * (largest["added_mib"] - chunk["added_mib"]) / extra
    ok = marginal <= args.max_marginal
    print(f"verdict: {'OK' if ok else 'FAIL'}: from {chunk['boxes']} to {largest['boxes']} boxes the peak grows "
          f"{marginal:.1f} MiB per 1,000 boxes (at most {args.max_marginal:g})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
