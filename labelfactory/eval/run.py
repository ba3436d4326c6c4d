"""Evaluate a run's label or prediction stage with the devkit-exact nuScenes metric.

GT comes from the ingest frames (all classes); predictions from any stage in the ``labels`` /
``proposals`` schema. Boxes stay in each frame's lidar frame (the metric is invariant to the rigid
lidar -> global motion), with ego translations for the class-range filter. On a KITTI run the KITTI
3D/BEV AP_R40 table (:mod:`labelfactory.eval.kitti`, GT from the label files) follows.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.data.rows import gt_table
from labelfactory.errors import StageError
from labelfactory.eval.boxes import EvalBoxes
from labelfactory.eval.kitti import eval_kitti_run, kitti_table
from labelfactory.eval.nuscenes import DetectionMetrics, evaluate
from labelfactory.eval.tables import per_class_table, summary_table
from labelfactory.geometry.boxes import transform_points
from labelfactory.schemas.codecs import box_array
from labelfactory.store.run import RunStore


def _boxes(tbl: pa.Table) -> np.ndarray:
    return box_array(tbl) if tbl.num_rows else np.zeros((0, 7))


def _ego(tbl: pa.Table, lidar2ego: dict[str, np.ndarray]) -> np.ndarray:
    boxes = _boxes(tbl)
    out = np.zeros((len(boxes), 3))
    fids = tbl.column("frame_id").to_pylist()
    for fid in set(fids):
        idx = [i for i, f in enumerate(fids) if f == fid]
        out[idx] = transform_points(boxes[idx, :3], lidar2ego[fid])
    return out


def _velocity(tbl: pa.Table) -> np.ndarray | None:
    if "vx" not in tbl.column_names:
        return None
    return np.stack([tbl.column("vx").to_numpy(zero_copy_only=False), tbl.column("vy").to_numpy(zero_copy_only=False)], axis=1)


def eval_tables(frames_tbl: pa.Table, pred: pa.Table, frames: list[str] | None = None) -> DetectionMetrics:
    """nuScenes metrics of ``pred`` against the GT of ``frames_tbl`` (restricted to ``frames``)."""
    lidar2ego = {f: np.asarray(m).reshape(4, 4) for f, m in zip(frames_tbl.column("frame_id").to_pylist(),
                                                               frames_tbl.column("lidar2ego").to_pylist())}
    gt = gt_table(frames_tbl)
    if frames is not None:
        keep = pa.array(frames)
        gt = gt.filter(pc.is_in(gt["frame_id"], keep)) if gt.num_rows else gt
        pred = pred.filter(pc.is_in(pred["frame_id"], keep)) if pred.num_rows else pred
    gt_boxes = EvalBoxes.from_boxes(gt.column("frame_id").to_pylist() if gt.num_rows else [], gt.column("class_name").to_pylist() if gt.num_rows else [],
                                    _boxes(gt), velocity=_velocity(gt) if gt.num_rows else None,
                                    num_pts=gt.column("num_points").to_numpy() if gt.num_rows else None,
                                    ego_translation=_ego(gt, lidar2ego) if gt.num_rows else None, source="GT")
    pred_boxes = EvalBoxes.from_boxes(pred.column("frame_id").to_pylist(), pred.column("class_name").to_pylist(), _boxes(pred),
                                      score=pred.column("score").to_numpy(zero_copy_only=False).astype(np.float64),
                                      velocity=_velocity(pred), ego_translation=_ego(pred, lidar2ego), source="predictions")
    return evaluate(gt_boxes, pred_boxes)


def _copies_note(copies: int, sources: tuple[str, ...], split) -> str:
    """The line that says which rows were not scored and what AP_seen then means."""
    return (f"Not scored: {copies} rows of source {', '.join(sources)} (copies of the seen-class GT). The seen "
            f"classes ({', '.join(split.seen)}) thus have no scored boxes here: their AP, AP_seen and mAP say "
            "nothing about this stage; AP_unseen scores its pseudo labels.")


def eval_stage(config, stage: str, out_dir: Path | None = None, frames: list[str] | None = None,
               exclude_sources: tuple[str, ...] = ("gt",)) -> tuple[DetectionMetrics, dict[str, Path]]:
    """Evaluate ``stage`` of a run; writes ``metrics.json`` and ``metrics.md`` into ``out_dir``."""
    store = RunStore(config.run.dir)
    frames_tbl = store.read_table("ingest")
    pred = store.read_table(stage)
    rows = pred.num_rows
    if "source" in pred.column_names and exclude_sources:
        pred = pred.filter(pc.invert(pc.is_in(pred["source"], pa.array(list(exclude_sources)))))
    metrics = eval_tables(frames_tbl, pred, frames)
    split = config.classes.split_obj()
    out_dir = Path(out_dir or store.reports_dir(f"eval_{stage}"))
    out_dir.mkdir(parents=True, exist_ok=True)
    md = f"# nuScenes detection metrics: {stage}\n\n{summary_table(metrics, split)}\n\n{per_class_table(metrics, split)}\n"
    if rows > pred.num_rows:
        md = md.replace("\n\n", f"\n\n{_copies_note(rows - pred.num_rows, exclude_sources, split)}\n\n", 1)
    kitti = eval_kitti_run(config, frames_tbl, pred, frames)
    if kitti is not None:
        md += f"\n# KITTI AP_R40 (3D and BEV): {stage}\n\n{kitti_table(kitti)}\n"
    (out_dir / "metrics.md").write_text(md)
    summary = {"stage": stage, "mAP": metrics.mean_ap, "NDS": metrics.nd_score, "AP_seen": metrics.ap_seen(split),
               "AP_unseen": metrics.ap_unseen(split), "label_aps": metrics.mean_dist_aps, "tp_errors": metrics.tp_errors}
    if kitti is not None:
        summary["kitti_ap_r40"] = kitti.ap
    (out_dir / "metrics.json").write_text(json.dumps(summary, indent=1, default=float))
    return metrics, {"markdown": out_dir / "metrics.md", "json": out_dir / "metrics.json"}
