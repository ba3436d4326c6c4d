"""Evaluate a run's label or prediction stage with the devkit-exact nuScenes metric.

Predictions come from any stage in the ``labels`` / ``proposals`` schema, GT from the dataset's
nuScenes tables or the ingest frames (all classes); both are scored in the GLOBAL frame, as the
devkit scores a ``labelfactory export --format nuscenes-submission`` file of the same stage
(:func:`eval_tables`). On a KITTI run the KITTI 3D/BEV AP_R40 table
(:mod:`labelfactory.eval.kitti`, GT from the label files) follows.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.classes import DEFAULT_VOCABULARY
from labelfactory.data.rows import gt_table
from labelfactory.errors import ConfigError, StageError
from labelfactory.eval.kitti import eval_kitti_run, kitti_table
from labelfactory.eval.nuscenes import DetectionMetrics, evaluate
from labelfactory.eval.nuscenes_gt import load_table_gt
from labelfactory.eval.run_boxes import ingest_gt_boxes, prediction_boxes
from labelfactory.eval.tables import per_class_table, summary_table
from labelfactory.store.run import RunStore


def table_dir_of(dataset) -> Path | None:
    """The nuScenes table folder the run's ``[dataset]`` reads (kinds backed by the nuScenes
    adapter: ``nuscenes``, ``synthetic``), None for other kinds."""
    from labelfactory.data.adapters import make_adapter
    from labelfactory.data.nuscenes import NuScenesAdapter, NuScenesConfig
    from labelfactory.data.synthetic_tables import SyntheticConfig

    if not isinstance(dataset, (NuScenesConfig, SyntheticConfig)):
        return None  # no tables; building the adapter would read the kind's index (a nuscenes-info .pkl)
    adapter = make_adapter(dataset)
    return adapter.table_dir if isinstance(adapter, NuScenesAdapter) else None


def eval_tables(frames_tbl: pa.Table, pred: pa.Table, frames: list[str] | None = None,
                dataset=None) -> DetectionMetrics:
    """nuScenes metrics of ``pred`` against the GT of the ingest ``frames_tbl`` (restricted to
    ``frames``), in the global frame (:mod:`labelfactory.eval.run_boxes`). With the run's
    ``dataset`` section of a nuScenes-table kind, GT, bike racks and sample order come from the
    tables as the devkit loads them (:mod:`labelfactory.eval.nuscenes_gt`); otherwise GT is the
    ingest GT taken back to the global frame."""
    if frames is not None:
        keep = pa.array(frames)
        frames_tbl = frames_tbl.filter(pc.is_in(frames_tbl["frame_id"], keep))
        pred = pred.filter(pc.is_in(pred["frame_id"], keep)) if pred.num_rows else pred
    pred_boxes = prediction_boxes(frames_tbl, pred)
    table_dir = table_dir_of(dataset)
    if table_dir is None:
        gt_boxes, racks, order = ingest_gt_boxes(frames_tbl, gt_table(frames_tbl)), None, None
    else:
        gt_boxes, racks, order = load_table_gt(table_dir, frames_tbl.column("frame_id").to_pylist())
    return evaluate(gt_boxes, pred_boxes, bike_racks=racks, sample_order=order)


def _copies_note(copies: int, sources: tuple[str, ...], split) -> str:
    """The line that says which rows were not scored and what AP_seen then means."""
    return (f"Not scored: {copies} rows of source {', '.join(sources)} (copies of the seen-class GT). The seen "
            f"classes ({', '.join(split.seen)}) thus have no scored boxes here: their AP, AP_seen and mAP say "
            "nothing about this stage; AP_unseen scores its pseudo labels.")


#: The frame sets ``eval --frames`` scores: every frame, the held-out scenes' (``[holdout]``:
#: nothing trained on them) or the training scenes' frames (the learned stages saw their labels).
FRAME_SETS: tuple[str, ...] = ("all", "heldout", "train")


def select_frames(frames_tbl: pa.Table, holdout, which: str) -> tuple[list[str] | None, str]:
    """The frame ids of the :data:`FRAME_SETS` entry ``which`` (None: all) and the line that says
    what was scored; an empty set is an error naming the fix."""
    if which not in FRAME_SETS:
        raise ConfigError(f"no frame set {which!r}", where="--frames", fix=f"use one of {', '.join(FRAME_SETS)}")
    ids, scenes = frames_tbl.column("frame_id").to_pylist(), frames_tbl.column("scene_id").to_pylist()
    if which == "all":
        val = sum(holdout.is_val(s) for s in scenes)
        return None, (f"Scored frames: all {len(ids)} ({val} of held-out scenes, {len(ids) - val} of training "
                      "scenes, whose labels the learned stages trained on; `--frames heldout` scores the held-out ones alone).")
    chosen = holdout.frames(ids, scenes, "heldout" if which == "heldout" else "train")
    what = "held-out scenes (nothing trained on them)" if which == "heldout" else "training scenes"
    return chosen, f"Scored frames: the {len(chosen)} of {len(ids)} frames of {what}."


def eval_stage(config, stage: str, out_dir: Path | None = None, frames: list[str] | None = None,
               exclude_sources: tuple[str, ...] = ("gt",), allow_stale: bool = False,
               frame_set: str | None = None) -> tuple[DetectionMetrics, dict[str, Path]]:
    """Evaluate ``stage`` of a run; writes ``metrics.json`` and ``metrics.md`` into ``out_dir``.
    ``frames`` (ids) or ``frame_set`` (a :data:`FRAME_SETS` name, :func:`select_frames`) restrict
    the scored frames; with ``frame_set`` the Markdown says which were scored. The nuScenes metric
    knows the nuscenes vocabulary only: another vocabulary is refused. A stage not fresh for
    ``config`` is refused unless ``allow_stale`` (then a warning):
    :func:`~labelfactory.runtime.planner.require_fresh`."""
    from labelfactory.runtime.planner import require_fresh

    vocabulary = config.classes.vocabulary_obj()
    if vocabulary.name != DEFAULT_VOCABULARY:
        raise ConfigError(f"the nuScenes evaluation scores the {DEFAULT_VOCABULARY} vocabulary's classes only; this run "
                          f"uses {vocabulary!r}", where="classes.vocabulary",
                          fix=f"evaluate a run with classes.vocabulary = \"{DEFAULT_VOCABULARY}\" (inspect this run's "
                              "pool with `labelfactory report`)")
    require_fresh(config, [stage], allow_stale)
    store = RunStore(config.run.dir)
    frames_tbl = store.read_table("ingest")
    scored = None
    if frame_set is not None:
        if frames is not None:
            raise ValueError("give frames or frame_set, not both")
        frames, scored = select_frames(frames_tbl, config.holdout, frame_set)
    pred = store.read_table(stage)
    rows = pred.num_rows
    if "source" in pred.column_names and exclude_sources:
        pred = pred.filter(pc.invert(pc.is_in(pred["source"], pa.array(list(exclude_sources)))))
    metrics = eval_tables(frames_tbl, pred, frames, config.dataset)
    split = config.classes.split_obj()
    out_dir = Path(out_dir or store.reports_dir(f"eval_{stage}"))
    out_dir.mkdir(parents=True, exist_ok=True)
    md = f"# nuScenes detection metrics: {stage}\n\n{summary_table(metrics, split)}\n\n{per_class_table(metrics, split)}\n"
    if rows > pred.num_rows:
        md = md.replace("\n\n", f"\n\n{_copies_note(rows - pred.num_rows, exclude_sources, split)}\n\n", 1)
    if scored:
        md = md.replace("\n\n", f"\n\n{scored}\n\n", 1)
    kitti = eval_kitti_run(config, frames_tbl, pred, frames)
    if kitti is not None:
        md += f"\n# KITTI AP_R40 (3D and BEV): {stage}\n\n{kitti_table(kitti)}\n"
    (out_dir / "metrics.md").write_text(md)
    summary = {"stage": stage, "frames": frame_set or ("given" if frames is not None else "all"), "mAP": metrics.mean_ap, "NDS": metrics.nd_score, "AP_seen": metrics.ap_seen(split),
               "AP_unseen": metrics.ap_unseen(split), "label_aps": metrics.mean_dist_aps, "tp_errors": metrics.tp_errors}
    if kitti is not None:
        summary["kitti_ap_r40"] = kitti.ap
    (out_dir / "metrics.json").write_text(json.dumps(summary, indent=1, default=float))
    return metrics, {"markdown": out_dir / "metrics.md", "json": out_dir / "metrics.json"}
