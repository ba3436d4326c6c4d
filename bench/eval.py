"""Benchmark: labelfactory's nuScenes evaluator vs the devkit-shaped per-box loop, one core.

    OMP_NUM_THREADS=1 python bench/eval.py [--frames 6000] [--preds 200] [--gt 40] [--loop-frames 60]

Synthetic scenes: ``--gt`` GT boxes per frame (nuScenes class mix, within 55 m, 20% NaN
velocities), ``--preds`` predictions per frame (noisy copies of most GT plus false positives,
scores rounded to 1e-3 so ties occur). Times ``evaluate()`` (filtering + 10 classes x 4
thresholds + metrics) on everything, and the devkit-shaped loop
(:mod:`labelfactory.eval.reference`, 40 ``accumulate`` calls on per-sample box lists) on the
first ``--loop-frames`` frames, extrapolated linearly to all frames (its cost is linear in the
number of frames at a fixed per-frame density). Both are checked to agree on the subset.
"""

from __future__ import annotations

import argparse
import os
import time
from labelfactory.data.synthetic.cli_args import add_smoke_arg

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from labelfactory.classes import CLASSES  # noqa: E402
from labelfactory.eval import DetectionConfig, EvalBoxes, accumulate_thresholds, evaluate  # noqa: E402
from labelfactory.eval.filter import filter_eval_boxes  # noqa: E402
from labelfactory.eval.reference import per_sample_lists, reference_accumulate  # noqa: E402

# rough nuScenes val class frequencies
CLASS_MIX = np.array([0.43, 0.08, 0.015, 0.02, 0.015, 0.19, 0.012, 0.01, 0.09, 0.14])


def synthetic(frames: int, n_gt: int, n_pred: int, seed: int = 0) -> tuple[EvalBoxes, EvalBoxes]:
    rng = np.random.default_rng(seed)
    mix = CLASS_MIX / CLASS_MIX.sum()
    g = frames * n_gt
    gt_cls = rng.choice(len(CLASSES), g, p=mix)
    r, a = rng.uniform(0, 55, g), rng.uniform(-np.pi, np.pi, g)
    gt_boxes = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-1, 1, g), rng.uniform(0.4, 8, (g, 3)),
                     rng.uniform(-np.pi, np.pi, g)]
    gt_vel = rng.normal(0, 3, (g, 2))
    gt_vel[rng.random(g) < 0.2] = np.nan
    gt_sample = np.repeat(np.array([f"sample-{i:05d}" for i in range(frames)]), n_gt)
    gt = EvalBoxes.from_boxes(gt_sample, np.array(CLASSES)[gt_cls], gt_boxes, velocity=gt_vel,
                              num_pts=rng.integers(0, 50, g), attribute=np.full(g, ""), source="bench gt")

    # per frame: noisy copies of ~85% of the GT, the rest false positives
    n_tp = int(0.85 * n_gt)
    src = (np.arange(frames)[:, None] * n_gt + rng.integers(0, n_gt, (frames, n_tp))).reshape(-1)
    tp_boxes = gt_boxes[src].copy()
    tp_boxes[:, :2] += rng.normal(0, 0.8, (src.size, 2))
    tp_cls = gt_cls[src]
    n_fp = n_pred - n_tp
    f = frames * n_fp
    r, a = rng.uniform(0, 60, f), rng.uniform(-np.pi, np.pi, f)
    fp_boxes = np.c_[r * np.cos(a), r * np.sin(a), np.zeros(f), rng.uniform(0.4, 8, (f, 3)), rng.uniform(-3, 3, f)]
    boxes = np.concatenate([tp_boxes.reshape(frames, n_tp, 7), fp_boxes.reshape(frames, n_fp, 7)], 1).reshape(-1, 7)
    cls = np.concatenate([tp_cls.reshape(frames, n_tp), rng.choice(len(CLASSES), (frames, n_fp), p=mix)], 1)
    scores = np.concatenate([rng.beta(4, 2, (frames, n_tp)), rng.beta(2, 4, (frames, n_fp))], 1)
    pred_sample = np.repeat(np.array([f"sample-{i:05d}" for i in range(frames)]), n_pred)
    pred = EvalBoxes.from_boxes(pred_sample, np.array(CLASSES)[cls.reshape(-1)], boxes,
                                score=np.round(scores.reshape(-1), 3), velocity=rng.normal(0, 3, (frames * n_pred, 2)),
                                source="bench pred")
    return gt, pred


def loop_eval(gt_lists, pred_lists, cfg: DetectionConfig) -> dict:
    return {(c, th): reference_accumulate(gt_lists, pred_lists, c, th) for c in CLASSES for th in cfg.dist_ths}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=6000)
    parser.add_argument("--preds", type=int, default=200)
    parser.add_argument("--gt", type=int, default=40)
    parser.add_argument("--loop-frames", type=int, default=60)
    add_smoke_arg(parser)
    args = parser.parse_args()
    if args.smoke:
        args.frames, args.preds, args.gt, args.loop_frames = 20, 20, 5, 4
    cfg = DetectionConfig.cvpr_2019()

    t0 = time.perf_counter()
    gt, pred = synthetic(args.frames, args.gt, args.preds)
    t_gen = time.perf_counter() - t0

    t0 = time.perf_counter()
    metrics = evaluate(gt, pred, cfg)
    t_ours = time.perf_counter() - t0

    # devkit-shaped loop on a subset (after the same filtering), extrapolated
    sub = args.loop_frames
    gt_sub = filter_eval_boxes(gt.select(slice(0, sub * args.gt)), cfg.class_range)
    pred_sub = filter_eval_boxes(pred.select(slice(0, sub * args.preds)), cfg.class_range)
    gt_lists, pred_lists = per_sample_lists(gt_sub), per_sample_lists(pred_sub)
    t0 = time.perf_counter()
    loop_mds = loop_eval(gt_lists, pred_lists, cfg)
    t_loop = time.perf_counter() - t0
    t0 = time.perf_counter()
    ours_sub = {(c, th): md for c in CLASSES
                for th, md in accumulate_thresholds(gt_sub, pred_sub, c, cfg.dist_ths).items()}
    t_ours_sub = time.perf_counter() - t0
    max_diff = max(float(np.nanmax(np.abs(getattr(loop_mds[k], f) - getattr(ours_sub[k], f)), initial=0.0))
                   for k in loop_mds for f in ("precision", "confidence", "trans_err", "scale_err", "orient_err"))

    scale = args.frames / sub
    rows = [
        ("synthetic data generation", f"{args.frames} x ({args.gt} GT, {args.preds} pred)", t_gen),
        ("labelfactory evaluate() (filter + 40 accumulate + metrics)", f"{len(gt)} GT, {len(pred)} pred", t_ours),
        ("labelfactory accumulate, subset (40 calls)", f"{sub} frames", t_ours_sub),
        ("devkit-shaped per-box loop, subset (40 calls)", f"{sub} frames", t_loop),
        ("devkit-shaped per-box loop, extrapolated x%.0f" % scale, f"{args.frames} frames (linear)", t_loop * scale),
    ]
    print(f"\nnuScenes detection eval benchmark (1 core, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']})\n")
    print("| step | size | seconds |")
    print("|---|---|---:|")
    for name, size, sec in rows:
        print(f"| {name} | {size} | {sec:.2f} |")
    print(f"\nspeed-up at {args.frames} frames: {t_loop * scale / t_ours:.0f}x "
          f"(extrapolated loop / evaluate); subset curves max |diff| = {max_diff:.1e}")
    print(f"mAP {metrics.mean_ap:.4f}  NDS {metrics.nd_score:.4f}")


if __name__ == "__main__":
    main()
