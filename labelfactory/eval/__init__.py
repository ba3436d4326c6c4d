"""labelfactory.eval: the nuScenes detection metric (devkit-exact), tables and exports.

Quick start::

    from labelfactory.eval import EvalBoxes, evaluate, per_class_table
    gt = EvalBoxes.from_boxes(frame_ids, gt_names, gt_boxes_xyzlwhyaw, velocity=gt_vel, num_pts=gt_pts)
    pred = EvalBoxes.from_boxes(frame_ids_p, pred_names, pred_boxes, score=scores, velocity=pred_vel)
    metrics = evaluate(gt, pred)                       # filters + matches + mAP/NDS, like DetectionEval
    print(metrics.mean_ap, metrics.nd_score, metrics.ap_unseen(split))
    print(per_class_table(metrics, split))

Lower level (proposal-quality reports, IoU matching)::

    md = accumulate(gt, pred, "car", dist_th=0.3, dist_fcn="iou_3d")   # match on IoU > 0.7
    ap = calc_ap(md); recall = md.max_recall
    m = match(gt, pred, "car", dist_ths=(0.5, 1, 2, 4))                 # raw TP/FP assignments

Modules: :mod:`.boxes` (``EvalBoxes``), :mod:`.matching` (greedy matching, distances),
:mod:`.nuscenes` (accumulate / calc_ap / calc_tp / evaluate), :mod:`.filter` (class range,
num_pts, bike racks), :mod:`.tables` (Markdown tables), :mod:`.export` (nuScenes submission
JSON, KITTI labels), :mod:`.constants` (the devkit's constants), :mod:`.config`
(``DetectionConfig``), :mod:`.reference` (the per-box devkit loop, for cross-checks),
:mod:`.run_boxes` (a run's boxes in the global frame), :mod:`.nuscenes_gt` (GT from the
nuScenes tables as the devkit's ``load_gt``), :mod:`.run` (the ``eval`` command).
"""

from labelfactory.eval.boxes import EvalBoxes
from labelfactory.eval.export import (
    FrameDetections,
    nuscenes_submission,
    read_nuscenes_submission,
    submission_to_frame,
    write_nuscenes_submission,
)
from labelfactory.eval.kitti_labels import (
    KittiLabels,
    boxes_to_kitti,
    kitti_to_boxes,
    parse_kitti_labels,
    read_kitti_labels,
    write_kitti_labels,
)
from labelfactory.eval.config import DetectionConfig
from labelfactory.eval.constants import (
    ATTRIBUTE_NAMES,
    CVPR_2019_CLASS_RANGE,
    TP_EXCLUSIONS,
    TP_METRIC_NAMES,
    TP_METRICS,
)
from labelfactory.eval.filter import (
    bike_rack_mask,
    class_range_mask,
    ego_distance,
    filter_eval_boxes,
    with_ego_translation,
)
from labelfactory.eval.matching import (
    DISTANCE_FUNCTIONS,
    Matching,
    SampleIndex,
    center_distance,
    iou_3d_distance,
    match,
)
from labelfactory.eval.nuscenes import (
    DetectionMetrics,
    MetricData,
    accumulate,
    accumulate_thresholds,
    calc_ap,
    calc_tp,
    evaluate,
)
from labelfactory.eval.tables import comparison_table, per_class_table, summary_table

__all__ = [
    "ATTRIBUTE_NAMES",
    "CVPR_2019_CLASS_RANGE",
    "DISTANCE_FUNCTIONS",
    "TP_EXCLUSIONS",
    "TP_METRICS",
    "TP_METRIC_NAMES",
    "DetectionConfig",
    "DetectionMetrics",
    "EvalBoxes",
    "FrameDetections",
    "KittiLabels",
    "Matching",
    "MetricData",
    "SampleIndex",
    "accumulate",
    "accumulate_thresholds",
    "bike_rack_mask",
    "boxes_to_kitti",
    "calc_ap",
    "calc_tp",
    "center_distance",
    "class_range_mask",
    "comparison_table",
    "ego_distance",
    "evaluate",
    "filter_eval_boxes",
    "iou_3d_distance",
    "kitti_to_boxes",
    "match",
    "nuscenes_submission",
    "parse_kitti_labels",
    "per_class_table",
    "read_kitti_labels",
    "read_nuscenes_submission",
    "submission_to_frame",
    "summary_table",
    "with_ego_translation",
    "write_kitti_labels",
    "write_nuscenes_submission",
]
