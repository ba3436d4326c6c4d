"""Reports and renders over a run directory: the glue behind ``labelfactory report`` / ``viz``.

Reads the run's artifacts (ingest frames + GT, a proposal or label stage, the detect2d backend
name) and hands plain tables to :mod:`labelfactory.report` and :mod:`labelfactory.viz`.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from labelfactory.data.rows import frame_from_row, gt_table
from labelfactory.errors import StageError
from labelfactory.eval.constants import CVPR_2019_CLASS_RANGE
from labelfactory.store.run import RunStore


def _stage_table(run_dir: Path, stage: str) -> pa.Table:
    return RunStore(run_dir).read_table(stage)


def box_stages() -> list[str]:
    """Registered stages whose rows are 3D boxes (the ones a report, eval or viz can draw or score)."""
    from labelfactory.geometry.boxes import BOX_COLUMNS
    from labelfactory.stages import all_stages

    need = {"frame_id", "class_name", "score", *BOX_COLUMNS}
    return [n for n, st in all_stages().items() if st.schema is not None and need <= set(st.schema.names)]


def check_box_stage(stage: str, option: str = "--stage") -> None:
    """A usage error (exit 2) naming the valid stages when ``stage`` is not a box stage."""
    valid = box_stages()
    if stage not in valid:
        from labelfactory.errors import ConfigError
        from labelfactory.stages import all_stages

        what = "holds no 3D boxes" if stage in all_stages() else "is not a stage"
        raise ConfigError(f"{stage!r} {what}", where=option, fix=f"use one of: {', '.join(valid)}")


def _wide_console():
    """A console wide enough for the report tables even when stdout is not a terminal."""
    from rich.console import Console

    console = Console()
    return console if console.is_terminal and console.width >= 160 else Console(width=180)


def detector_name(run_dir: Path) -> str:
    """The detect2d backend of a run ('simulated', 'hf:<model>', ...), or 'not stated'."""
    try:
        dets = RunStore(run_dir).read_table("detect2d", columns=["detector"])
    except Exception:  # noqa: BLE001 - no detect2d output: nothing to state
        return "not stated"
    names = sorted(set(dets.column("detector").to_pylist()))
    return ", ".join(names) if names else "not stated"


def pseudo_labels_only(labels: pa.Table, gt: pa.Table, split) -> tuple[pa.Table, pa.Table, str]:
    """A label pool scored for what it adds: when ``labels`` hold copies of the seen GT
    (``source == "gt"``), those rows and the seen-class GT are left out, so the scores are the
    pseudo labels' against the unseen-class GT (never "proposals 0, AP 0" rows for the copied
    classes dragging the ``all`` group). Returns ``(labels, gt, note)``; the note ("" when
    nothing was left out) says what was left out and why."""
    if "source" not in labels.column_names:
        return labels, gt, ""
    is_copy = pc.equal(labels["source"], "gt")
    copies = pc.sum(is_copy).as_py() or 0
    if not copies:
        return labels, gt, ""
    unseen = pa.array(list(split.unseen), pa.string())
    gt = gt.filter(pc.is_in(gt["class_name"], value_set=unseen))
    note = (f"{copies} rows are copies of the seen-class GT ({', '.join(split.seen)}): left out with the "
            f"seen-class GT; scored: the pseudo labels against the unseen-class GT ({', '.join(split.unseen)})")
    return labels.filter(pc.invert(is_copy)), gt, note


def report_stage(config, stage: str, out_dir: Path | None = None, title: str | None = None,
                 frames: list[str] | None = None, embed_frames: int = 2, allow_stale: bool = False) -> dict[str, Path]:
    """Proposal-quality report of ``stage`` (gbs, discovery, fuse, refine, ...) against full GT.
    Refuses a stage not fresh for ``config`` unless ``allow_stale`` (then warns):
    :func:`~labelfactory.runtime.planner.require_fresh`."""
    from labelfactory.report import print_report, proposal_report, write_report
    from labelfactory.runtime.planner import require_fresh
    from labelfactory.viz import render_frame

    check_box_stage(stage)
    require_fresh(config, [stage], allow_stale)
    run_dir = Path(config.run.dir)
    frames_tbl = _stage_table(run_dir, "ingest")
    split = config.classes.split_obj()
    labels, gt, copies_note = pseudo_labels_only(_stage_table(run_dir, stage), gt_table(frames_tbl), split)
    frame_ids = frames or frames_tbl.column("frame_id").to_pylist()
    detector = detector_name(run_dir)
    notes = [f"stage: {stage}", f"run: {run_dir}", f"split: {split.name}"]
    if copies_note:
        notes.append(copies_note)
    if "simulated" in detector:
        notes.append("2D detections: SIMULATED (projected GT with a noise model, not a real detector)")
    report = proposal_report(gt, labels, split, frames=frame_ids,
                             class_range=dict(CVPR_2019_CLASS_RANGE), detector=detector)
    out_dir = Path(out_dir or RunStore(run_dir).reports_dir(stage))
    rows = {r["frame_id"]: r for r in frames_tbl.to_pylist()}
    points = lidar2ego = None
    embed: list[Path] = []
    if report.example is not None and report.example.frame_id in rows:
        ex = frame_from_row(rows[report.example.frame_id])
        points, lidar2ego = ex.points(), ex.lidar2ego
    for fid in frame_ids[:embed_frames]:
        embed += render_frame(frame_from_row(rows[fid]), labels, out_dir / "_render", camera_scale=0.5)[:2]
    paths = write_report(report, out_dir, title or f"{stage} proposals vs GT", notes, detector=detector,
                         points=points, lidar2ego=lidar2ego, embed=embed)
    print_report(report, title or f"{stage} proposals vs GT", notes, console=_wide_console())
    return paths


def render_run(config, stage: str | None, out_dir: Path, frames: list[str] | None = None, count: int = 4,
               cameras: bool = True, allow_stale: bool = False) -> list[Path]:
    """BEV + camera PNGs of some frames of a run, labels from ``stage`` (None: GT only); stale
    stages as in :func:`report_stage`."""
    from labelfactory.runtime.planner import require_fresh
    from labelfactory.viz import render_frames

    if stage:
        check_box_stage(stage)
    require_fresh(config, [stage or "ingest"], allow_stale)
    run_dir = Path(config.run.dir)
    frames_tbl = _stage_table(run_dir, "ingest")
    labels = _stage_table(run_dir, stage) if stage else None
    rows = frames_tbl.to_pylist()
    chosen = [r for r in rows if r["frame_id"] in frames] if frames else rows[:count]
    if frames and len(chosen) != len(set(frames)):
        missing = sorted(set(frames) - {r["frame_id"] for r in chosen})
        raise StageError(f"frames not in this run: {missing[:5]}", where=run_dir / "ingest",
                         fix="use frame ids from `labelfactory inspect runs/<name>/ingest`")
    return render_frames((frame_from_row(r) for r in chosen), labels, out_dir, cameras=cameras)
