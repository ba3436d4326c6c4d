"""``labelfactory report pool``: unseen-class quality of every label source and of the fused pool.

On the held-out scenes (``config.holdout``), for the unseen classes of the split only:

* ``gbs``: raw GBS proposals; ``local``: teacher-rectified GBS proposals (``refine``, source
  local); ``global``: the teacher's own detections (``refine``, source global); ``fused``: the
  pseudo labels of the fused pool (``fuse``, all rows but the seen GT copies); ``pool``: the
  final pool, the fused pool refined over time (``track``; when that stage has run).
* Per source (:func:`labelfactory.report.proposal_report`, devkit matching, CVPR-2019 class
  ranges, GT without LiDAR points dropped): AP with centre-distance matching (mean over 0.5 / 1 /
  2 / 4 m and at each), AP at 3D IoU 0.25, recall and precision at 2 m, and the mean centre,
  scale (1 - aligned IoU) and yaw errors of the 2 m matches — all as means over the unseen
  classes that have GT.
* :func:`paired_refinement` — the like-for-like check of the local stream: every local row next
  to the GBS box it rectified, both scored against the same GT box (the nearest GT of the class
  within 2 m of the GBS centre): mean errors before / after and the share of boxes improved,
  overall and per class (yaw with the devkit's semantics: cones have none, barriers period pi).
* :func:`all_class_rectification` — the same pairing for every class, seen ones included, from a
  forward pass of the frozen teacher over the held-out frames, with per-class heading-flip counts.
* Per column, per unseen class: heading reversal, scale and velocity errors of the boxes matched
  to GT (:mod:`labelfactory.tracking.metrics`); ``pool.json``'s ``columns`` holds them with each
  column's ``ap``, ``recall_2m`` and ``precision_2m``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.classes import CLASSES, HALF_TURN_SYMMETRIC, HEADINGLESS, Split
from labelfactory.data.rows import frame_from_row, gt_table
from labelfactory.eval.constants import CVPR_2019_CLASS_RANGE
from labelfactory.eval.nuscenes import angle_diff, box_errors, mean_error
from labelfactory.geometry.boxes import BOX_COLUMNS
from labelfactory.report import proposal_report
from labelfactory.report.model import ProposalReport
from labelfactory.schemas import LABELS
from labelfactory.schemas.codecs import box_array, read_boxes
from labelfactory.store.run import RunStore
from labelfactory.tracking import metrics as track_metrics

#: Pool sources in report order.
POOL_SOURCES: tuple[str, ...] = ("gbs", "local", "global", "fused", "pool")
PAIR_RADIUS = 2.0  # m: a GBS box is paired with the nearest same-class GT within this BEV distance


def val_frames(frames_tbl: pa.Table, holdout) -> list[str]:
    """Frame ids of the held-out (validation) scenes, in table order."""
    return [f for f, s in zip(frames_tbl.column("frame_id").to_pylist(), frames_tbl.column("scene_id").to_pylist())
            if holdout.is_val(s)]


def held_out_frames(frames_tbl: pa.Table, holdout) -> list[str]:
    """:func:`val_frames`, or a :class:`~labelfactory.errors.ConfigError` naming the fix when no scene
    is held out (:meth:`~labelfactory.config.HoldoutSection.frames`)."""
    return holdout.frames(frames_tbl.column("frame_id").to_pylist(), frames_tbl.column("scene_id").to_pylist(),
                          "heldout")


def _read(run_dir: Path, stage: str) -> pa.Table:
    return RunStore(run_dir).read_table(stage)


def pool_sources(run_dir: Path, split: Split) -> dict[str, pa.Table]:
    """Unseen-class rows of each :data:`POOL_SOURCES` entry of a run."""
    unseen = pa.array(list(split.unseen))
    gbs = _read(run_dir, "gbs")
    refine = _read(run_dir, "refine")
    fuse = _read(run_dir, "fuse")
    tables = {
        "gbs": gbs,
        "local": refine.filter(pc.equal(refine["source"], "local")),
        "global": refine.filter(pc.equal(refine["source"], "global")),
        "fused": fuse.filter(pc.not_equal(fuse["source"], "gt")),
    }
    if RunStore(run_dir).has_output("track"):
        pool = _read(run_dir, "track")
        tables["pool"] = pool.filter(pc.not_equal(pool["source"], "gt"))
    return {k: t.filter(pc.is_in(t["class_name"], unseen)) for k, t in tables.items()}


def paired_refinement(gbs: pa.Table, local: pa.Table, gt: pa.Table, frames: list[str]) -> dict:
    """Errors of GBS boxes and of their local refinements against the same GT (see module doc)."""
    wanted = set(frames)
    g = gt.filter(pc.is_in(gt["frame_id"], pa.array(frames))).to_pandas() if gt.num_rows else None
    by_id = {pid: i for i, pid in enumerate(gbs.column("proposal_id").to_pylist())}
    gbs_boxes, local_boxes = box_array(gbs), box_array(local)
    pairs_before, pairs_after, pairs_gt, pairs_cls = [], [], [], []
    for k, (fid, cls, parents) in enumerate(zip(local.column("frame_id").to_pylist(), local.column("class_name").to_pylist(),
                                                local.column("parents").to_pylist())):
        if fid not in wanted or not parents or parents[0] not in by_id or g is None:
            continue
        before = gbs_boxes[by_id[parents[0]]]
        cand = g[(g.frame_id == fid) & (g.class_name == cls) & (g.num_points > 0)]
        if cand.empty:
            continue
        dist = np.hypot(cand.x.to_numpy() - before[0], cand.y.to_numpy() - before[1])
        j = int(np.argmin(dist))
        if dist[j] > PAIR_RADIUS:
            continue
        pairs_before.append(before)
        pairs_after.append(local_boxes[k])
        pairs_gt.append(cand[list(BOX_COLUMNS)].to_numpy(dtype=np.float64)[j])
        pairs_cls.append(cls)
    n = len(pairs_gt)
    if n == 0:
        return {"pairs": 0}
    e0 = box_errors(np.asarray(pairs_before), np.asarray(pairs_gt), pairs_cls)
    e1 = box_errors(np.asarray(pairs_after), np.asarray(pairs_gt), pairs_cls)
    out: dict = {"pairs": n}
    for key in ("center", "scale", "yaw"):
        ok = np.isfinite(e0[key])
        out[key] = {"gbs": float(e0[key][ok].mean()), "local": float(e1[key][ok].mean()),
                    "improved": float((e1[key][ok] < e0[key][ok]).mean()), "pairs": int(ok.sum())}
    flips = heading_flips(np.asarray(pairs_before), np.asarray(pairs_after), np.asarray(pairs_gt), pairs_cls)
    out["per_class"] = {
        c: {key: {"gbs": mean_error(e0[key][m]), "local": mean_error(e1[key][m])}
            for key in ("center", "scale", "yaw")} | {"pairs": int(m.sum()), "flips": flips.get(c)}
        for c in sorted(set(pairs_cls)) for m in [np.asarray(pairs_cls) == c]
    }
    return out


def heading_flips(before: np.ndarray, after: np.ndarray, gt: np.ndarray, classes: list[str]) -> dict[str, dict]:
    """Per class with a full-turn heading: how many GBS headings were reversed (more than a quarter
    turn from the GT's), how many of those the refinement turned back, and how many correct ones
    it turned the wrong way. Boxes (N, 7); ``classes`` (N,)."""
    cls = np.asarray(classes, dtype=object)
    need = np.abs(angle_diff(gt[:, 6], before[:, 6], 2 * np.pi)) > np.pi / 2
    turned = np.abs(angle_diff(after[:, 6], before[:, 6], 2 * np.pi)) > np.pi / 2
    return {c: {"reversed": int((need & m).sum()), "turned_back": int((need & turned & m).sum()),
                "turned_wrong": int((~need & turned & m).sum())}
            for c in sorted(set(classes)) if c not in HEADINGLESS and c not in HALF_TURN_SYMMETRIC
            for m in [cls == c]}


def all_class_rectification(run_dir: Path, frames_tbl: pa.Table, gbs: pa.Table, frames: list[str]) -> dict:
    """:func:`paired_refinement` over every class of :func:`rectify_all_classes`: seen classes show
    what the local stream learned, unseen ones what of it transfers."""
    local = rectify_all_classes(run_dir, frames_tbl, gbs, frames)
    return paired_refinement(gbs, local, gt_table(frames_tbl), frames) if local.num_rows else {"pairs": 0}


def rectify_all_classes(run_dir: Path, frames_tbl: pa.Table, gbs: pa.Table, frames: list[str]) -> pa.Table:
    """The frozen teacher's local rectification of *every* GBS box of ``frames`` (``labels`` rows,
    source ``local``), seen classes included — ``refine`` writes unseen-class rows only. One
    forward pass per frame with refine's query set under its default thread count, so unseen rows
    equal refine's (at ``refine.threads`` = 1)."""
    from labelfactory.models import InputSpec
    from labelfactory.models.checkpoint import load_artifact
    from labelfactory.models.threads import torch_threads
    from labelfactory.stages.refine import RefineConfig, local_rows, teacher_pass

    teacher = load_artifact({"teacher": RunStore(run_dir).artifact_dir("teacher")}, "teacher", "teacher")
    spec = InputSpec.for_teacher(teacher.cfg)
    wanted = pa.array(frames)
    rows = frames_tbl.filter(pc.is_in(frames_tbl["frame_id"], wanted)).to_pylist()
    gbs = gbs.filter(pc.is_in(gbs["frame_id"], wanted))
    every_class = np.arange(len(CLASSES), dtype=np.int64)
    parts = []
    for row in rows:
        t = gbs.filter(pc.equal(gbs["frame_id"], row["frame_id"]))
        if t.num_rows == 0:
            continue
        proposals = read_boxes(t, source="gbs")
        with torch_threads(RefineConfig().threads):
            pred = teacher_pass(teacher, spec, frame_from_row(row), proposals)
        parts.append(local_rows(row["frame_id"], proposals, pred.refined, every_class, RefineConfig()))
    return pa.concat_tables(parts) if parts else LABELS.empty_table()


def _row(name: str, report: ProposalReport) -> dict:
    u = report.groups["unseen"]
    return {
        "source": name, "boxes": u.num_proposals, "gt": u.num_gt, "AP": u.ap, "AP@0.5m": u.ap_center["0.5"],
        "AP@1m": u.ap_center["1"], "AP@2m": u.ap_center["2"], "AP@4m": u.ap_center["4"], "AP@IoU0.25": u.ap_iou["0.25"],
        "recall@2m": u.recall, "precision@2m": u.precision, "center_err": u.trans_err, "scale_err": u.scale_err,
        "yaw_err": u.yaw_err, "per_class_AP": {c.name: c.ap for c in report.classes if c.group == "unseen" and c.num_gt},
    }


def _fmt(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}" if isinstance(v, float) else str(v)


def _markdown(rows: list[dict], paired: dict, all_classes: dict, transfer: dict | None, split: Split, frames: int,
              run_dir: Path) -> str:
    cols = ["source", "boxes", "AP", "AP@0.5m", "AP@1m", "AP@2m", "AP@4m", "AP@IoU0.25", "recall@2m", "precision@2m",
            "center_err", "scale_err", "yaw_err"]
    lines = [f"# Unseen-class label pool: {run_dir}", "",
             f"Split {split.name} (unseen: {', '.join(split.unseen)}); {frames} held-out frames; "
             f"{rows[0]['gt'] if rows else 0} unseen GT boxes with LiDAR points in class range.", "",
             "| " + " | ".join(cols) + " |", "|" + "|".join(["---"] + ["---:"] * (len(cols) - 1)) + "|"]
    lines += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for r in rows]
    classes = sorted({c for r in rows for c in r["per_class_AP"]})
    lines += ["", "Per-class AP (centre distance, mean over 0.5/1/2/4 m):", "",
              "| source | " + " | ".join(classes) + " |", "|---|" + "---:|" * len(classes)]
    lines += ["| " + r["source"] + " | " + " | ".join(_fmt(r["per_class_AP"].get(c, math.nan)) for c in classes) + " |"
              for r in rows]
    if paired.get("pairs"):
        lines += ["", f"Local refinement, paired ({paired['pairs']} GBS boxes within {PAIR_RADIUS:g} m of a GT of their class):",
                  "", "| error | pairs | GBS | local | improved |", "|---|---:|---:|---:|---:|"]
        lines += [f"| {k} | {paired[k]['pairs']} | {paired[k]['gbs']:.3f} | {paired[k]['local']:.3f} | {paired[k]['improved']:.0%} |"
                  for k in ("center", "scale", "yaw")]
        lines += ["", "Per class, GBS -> local (yaw: period pi for barriers, none for cones, as in the devkit):", "",
                  "| class | pairs | center | scale | yaw |", "|---|---:|---:|---:|---:|"]
        lines += _class_rows(paired["per_class"], split, with_group=False)
    if all_classes.get("pairs"):
        lines += ["", "The teacher's rectification of every class on the held-out frames (seen: what the local stream "
                  "learned; unseen: what of it transfers). Headings: reversed GBS headings / turned back / correct ones "
                  "turned the wrong way:", "",
                  "| class | group | pairs | center | scale | yaw | headings |", "|---|---|---:|---:|---:|---:|---:|"]
        lines += _class_rows(all_classes["per_class"], split, with_group=True)
    if transfer:
        lines += _transfer_lines(transfer)
    return "\n".join(lines) + "\n"


def _transfer_lines(t: dict) -> list[str]:
    """The teacher's leave-one-seen-class-out transfer calibration (``model.json``'s ``transfer``)."""
    flip = "never" if t["flip_threshold"] >= 1.0 else f"P(flip) > {t['flip_threshold']:g}"
    if "cover_cap" in t:
        cap, top = t["cover_cap"], t["top_margin"]
        shift = f"shift (margin {t['cover_margin']:g} m, cap {cap:g} m)" if cap > 0 else "no shift"
        rise = "no rise" if top is None else f"top raised to the highest return + {top:g} m"
        cover, stages = f"the return cover ({shift}, {rise}), then ", ("gbs", "cover", "full", "calibrated")
    else:  # a teacher from before the return cover
        cover, stages = "", ("gbs", "full", "calibrated")
    lines = ["", f"Transfer calibration (leave one seen class out; training frames): unseen classes get "
             f"{cover}centre x {t['center']:g}, size x {t['size']:g}, yaw residual x {t['yaw']:g}, "
             f"flip {flip}. Each held-out seen class predicted by the probe that never saw it, "
             + " -> ".join({"gbs": "GBS", "cover": "cover", "full": "full correction", "calibrated": "calibrated"}[s]
                           for s in stages) + ":", "",
             "| held-out class | pairs | center | scale | yaw |", "|---|---:|---:|---:|---:|"]
    for c, v in t.get("per_class", {}).items():
        cells = [" -> ".join(_fmt(v[k][s]) for s in stages) for k in ("center", "scale", "yaw")]
        lines.append(f"| {c} | {v['pairs']} | " + " | ".join(cells) + " |")
    return lines


def _class_rows(per_class: dict, split: Split, with_group: bool) -> list[str]:
    out = []
    for c, v in per_class.items():
        cells = [c, *(["seen" if split.is_seen(c) else "unseen"] if with_group else []), str(v["pairs"])]
        cells += [f"{_fmt(v[k]['gbs'])} -> {_fmt(v[k]['local'])}" for k in ("center", "scale", "yaw")]
        if with_group:
            f = v.get("flips")
            cells.append(f"{f['reversed']} / {f['turned_back']} / {f['turned_wrong']}" if f else "n/a")
        out.append("| " + " | ".join(cells) + " |")
    return out


def pool_report(config, out_dir: Path | None = None, allow_stale: bool = False) -> tuple[str, dict]:
    """The pool report of ``config``'s run on its held-out frames: (Markdown, JSON-ready dict);
    also written to ``out_dir`` (default ``<run>/reports/pool``) as ``pool.md`` / ``pool.json``.
    The stages it reads must be fresh for ``config`` unless ``allow_stale`` (then a warning):
    :func:`~labelfactory.runtime.planner.require_fresh`."""
    from labelfactory.runtime.planner import require_fresh

    run_dir = Path(config.run.dir)
    require_fresh(config, ["gbs", "refine", "fuse", *(["track"] if RunStore(run_dir).has_output("track") else [])],
                  allow_stale)
    split = config.classes.split_obj()
    frames_tbl = _read(run_dir, "ingest")
    frames = held_out_frames(frames_tbl, config.holdout)
    gt = gt_table(frames_tbl)
    sources = pool_sources(run_dir, split)
    rows = []
    columns = {}
    for name in (n for n in POOL_SOURCES if n in sources):
        rep = proposal_report(gt, sources[name], split, frames=frames, class_range=dict(CVPR_2019_CLASS_RANGE))
        rows.append(_row(name, rep))
        per_class = track_metrics.class_errors(gt, sources[name], list(split.unseen), frames, dict(CVPR_2019_CLASS_RANGE))
        columns[name] = {"ap": rows[-1]["AP"], "recall_2m": rows[-1]["recall@2m"],
                         "precision_2m": rows[-1]["precision@2m"], "unseen": track_metrics.pooled(per_class),
                         "per_class": per_class}
    paired = paired_refinement(sources["gbs"], sources["local"], gt, frames)
    all_classes = all_class_rectification(run_dir, frames_tbl, _read(run_dir, "gbs"), frames)
    store = RunStore(run_dir)
    transfer = store.read_artifact_info("teacher").get("transfer") if store.has_output("teacher") else None
    md = _markdown(rows, paired, all_classes, transfer, split, len(frames), run_dir)
    md += "\n".join(track_metrics.markdown_lines(columns)) + "\n"
    result = {"columns": columns, "run": str(run_dir), "split": split.name, "unseen": list(split.unseen), "frames": len(frames),
              "sources": rows, "paired_refinement": paired, "all_class_rectification": all_classes,
              "transfer_calibration": transfer}
    out_dir = Path(out_dir or store.reports_dir("pool"))
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "pool.md").write_text(md)
    result = _nan_to_none(result)
    (out_dir / "pool.json").write_text(json.dumps(result, indent=1) + "\n")
    return md, result


def _nan_to_none(obj):
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_nan_to_none(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
