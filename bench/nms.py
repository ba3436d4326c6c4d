"""Benchmark: rotated BEV IoU matrix and class-agnostic NMS vs a shapely reference.

Scenes look like the fuse stage's input: N boxes = N/5 objects (cars, pedestrians, trucks)
scattered over 100 m x 100 m, each proposed 5 times with jitter (0.3 m, 10 % size, 0.1 rad).
The "crowded" rows put all boxes in a 12 m x 12 m square, which drives the NMS into its
per-keep fallback. The reference is the best plain-shapely implementation we know: an STRtree
finds intersecting footprints, ``shapely.intersection`` computes their areas vectorised; its NMS
queries the tree per kept box. Both sides must agree (``agree`` column: max |IoU difference| or
whether the kept lists are identical).

Run: ``OMP_NUM_THREADS=1 python bench/nms.py [--sizes 100 1000 3000] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import shapely

from labelfactory.geometry.boxes import bev_corners
from labelfactory.geometry.iou import bev_iou
from labelfactory.geometry.nms import nms_bev

SIZES = {"car": (4.6, 1.95, 1.7), "pedestrian": (0.7, 0.7, 1.75), "truck": (7.0, 2.5, 2.9)}
THRESHOLD = 0.1  # FnP-style BEV fusion threshold


def scene(n: int, extent: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` boxes (n, 7) and scores (n,): n/5 objects in a square of side ``extent`` metres, 5 proposals each."""
    rng = np.random.default_rng(seed)
    objects = max(1, n // 5)
    dims = np.array(list(SIZES.values()))[rng.choice(len(SIZES), objects, p=[0.6, 0.3, 0.1])]
    centres = np.column_stack([rng.uniform(-extent / 2, extent / 2, (objects, 2)), rng.uniform(-1, 1, objects)])
    yaws = rng.uniform(-np.pi, np.pi, objects)
    obj = np.repeat(np.arange(objects), 5)[:n]
    boxes = np.column_stack([
        centres[obj] + rng.normal(0, 0.3, (n, 3)),
        dims[obj] * rng.uniform(0.9, 1.1, (n, 3)),
        yaws[obj] + rng.normal(0, 0.1, n),
    ])
    return boxes, rng.random(n)


def polygons(boxes: np.ndarray) -> np.ndarray:
    return shapely.polygons(bev_corners(boxes))


def shapely_iou_matrix(boxes: np.ndarray) -> np.ndarray:
    polys = polygons(boxes)
    tree = shapely.STRtree(polys)
    i, j = tree.query(polys, predicate="intersects")
    inter = shapely.area(shapely.intersection(polys[i], polys[j]))
    area = boxes[:, 3] * boxes[:, 4]
    out = np.zeros((len(boxes), len(boxes)))
    out[i, j] = inter / (area[i] + area[j] - inter)
    return out


def shapely_nms(boxes: np.ndarray, scores: np.ndarray, thr: float) -> np.ndarray:
    order = np.argsort(-scores, kind="stable")
    polys = polygons(boxes)
    area = boxes[:, 3] * boxes[:, 4]
    tree = shapely.STRtree(polys)
    rank = np.empty(len(boxes), dtype=np.int64)
    rank[order] = np.arange(len(boxes))
    alive = np.ones(len(boxes), dtype=bool)
    keep = []
    for k in order:
        if not alive[k]:
            continue
        keep.append(k)
        cand = tree.query(polys[k], predicate="intersects")
        cand = cand[(rank[cand] > rank[k]) & alive[cand]]
        if cand.size:
            inter = shapely.area(shapely.intersection(polys[k], polys[cand]))
            alive[cand[inter / (area[k] + area[cand] - inter) > thr]] = False
    return np.asarray(keep, dtype=np.int64)


def best_time(fn, repeat: int):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 3000])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--smoke", action="store_true", help="tiny sizes: the script runs end to end (CI), no timing worth reading")
    args = parser.parse_args()
    if args.smoke:
        args.sizes, args.repeat = [50], 1

    cases = [("spread", n, 100.0) for n in args.sizes] + ([] if args.smoke else [("crowded", 1000, 12.0)])
    header = (f"{'op':<10} {'scene':<8} {'N':>5} {'ours ms':>9} {'ours box/s':>11} {'shapely ms':>11} "
              f"{'shapely box/s':>14} {'ratio':>7}  agree")
    print(f"BEV IoU matrix (N x N) and class-agnostic BEV NMS, IoU > {THRESHOLD}; best of {args.repeat}")
    print(header)
    print("-" * len(header))
    for name, n, extent in cases:
        boxes, scores = scene(n, extent)
        for op in ("iou", "nms"):
            if op == "iou":
                t_ours, ours = best_time(lambda: bev_iou(boxes, boxes), args.repeat)
                t_ref, ref = best_time(lambda: shapely_iou_matrix(boxes), max(1, args.repeat // 2))
                agree = f"max|d|={np.abs(ours - ref).max():.1e}"
            else:
                t_ours, ours = best_time(lambda: nms_bev(boxes, scores, THRESHOLD), args.repeat)
                t_ref, ref = best_time(lambda: shapely_nms(boxes, scores, THRESHOLD), max(1, args.repeat // 2))
                agree = f"same={ours.tolist() == ref.tolist()} kept={len(ours)}"
            print(f"{op:<10} {name:<8} {n:>5} {t_ours * 1e3:>9.2f} {n / t_ours:>11,.0f} {t_ref * 1e3:>11.2f} "
                  f"{n / t_ref:>14,.0f} {t_ref / t_ours:>6.1f}x  {agree}")


if __name__ == "__main__":
    main()
