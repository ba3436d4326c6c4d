"""Render a :class:`~labelfactory.report.proposals.ProposalReport`: Markdown, JSON, PNGs, terminal.

``write_report`` writes ``report.md``, ``report.json``, ``recall_vs_distance.png`` and (when the
report holds an example frame) ``bev_<frame>.png``; ``print_report`` prints the same tables with
rich. Every output states the detector, and shows ``2D detections: SIMULATED`` at the top when
the detector or a note says the 2D detections were simulated.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")  # headless: no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from labelfactory.errors import DataError  # noqa: E402
from labelfactory.eval.tables import markdown_table  # noqa: E402
from labelfactory.report.model import ProposalReport  # noqa: E402
from labelfactory.report.proposals import AR_IOU_THS, CENTER_THS, DISTANCE_EDGES, GROUPS, IOU_THS  # noqa: E402
from labelfactory.viz.bev import render_bev  # noqa: E402
from labelfactory.viz.colors import OKABE_ITO  # noqa: E402

SIMULATED_BANNER = "2D detections: SIMULATED"
GROUP_COLORS = {"all": OKABE_ITO["black"], "seen": OKABE_ITO["blue"], "unseen": OKABE_ITO["vermillion"]}


def is_simulated(detector: str, notes: Sequence[str]) -> bool:
    """True when the detector name or any note says the 2D detections were simulated."""
    texts = [detector, *notes]
    return any(re.search(r"\bsimulat", t, re.IGNORECASE) and not re.search(r"\bnot\s+simulat", t, re.IGNORECASE)
               for t in texts)


def write_report(
    report: ProposalReport,
    out_dir: str | Path,
    title: str,
    notes: list[str],
    *,
    detector: str | None = None,
    points: np.ndarray | None = None,
    lidar2ego: np.ndarray | None = None,
    embed: Sequence[str | Path] = (),
) -> dict[str, Path]:
    """Write the report files into ``out_dir`` and return ``{kind: path}``.

    Kinds: ``markdown``, ``json``, ``recall_vs_distance``, ``bev`` (if ``report.example``) and
    ``embed_<i>`` for each PNG of ``embed`` (e.g. a few ``viz --frames`` renders), copied into
    ``out_dir/frames/`` and linked from the Markdown. ``detector`` overrides
    ``report.detector``; ``points`` (P, >=3) and ``lidar2ego`` (4, 4) are the example frame's
    LiDAR points and pose for its BEV (``report.example.frame_id`` names the frame).
    The JSON holds ``report.to_dict()`` with these ``notes`` plus ``title`` and
    ``simulated_2d_detections``; :func:`read_report` loads it back.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = replace(report, notes=list(notes), detector=report.detector if detector is None else detector)
    paths: dict[str, Path] = {}
    paths["recall_vs_distance"] = plot_recall_vs_distance(report, out_dir / "recall_vs_distance.png", title)
    if report.example is not None:
        ex = report.example
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", ex.frame_id)
        paths["bev"] = render_bev(
            points, np.asarray(ex.gt_boxes).reshape(-1, 7), ex.gt_classes, np.asarray(ex.boxes).reshape(-1, 7),
            ex.classes, ex.sources, out_dir / f"bev_{stem}.png",
            title=f"{ex.frame_id}: GT vs top {len(ex.boxes)} proposals", lidar2ego=lidar2ego,
        )
    for i, src in enumerate(embed):
        src = Path(src)
        if not src.is_file():
            raise DataError("image to embed not found", where=src,
                            fix="render it first (labelfactory viz --frames) or drop it")
        dst = out_dir / "frames" / src.name
        dst.parent.mkdir(exist_ok=True)
        if src.resolve() != dst.resolve():
            shutil.copyfile(src, dst)
        paths[f"embed_{i}"] = dst
    md = out_dir / "report.md"
    md.write_text(markdown_report(report, title, {k: p.relative_to(out_dir) for k, p in paths.items()}))
    paths["markdown"] = md
    js = out_dir / "report.json"
    payload = {"title": title, "simulated_2d_detections": is_simulated(report.detector, report.notes), **report.to_dict()}
    js.write_text(json.dumps(payload, indent=1, allow_nan=False))
    paths["json"] = js
    return paths


def read_report(path: str | Path) -> ProposalReport:
    """Load a ``report.json`` written by :func:`write_report`."""
    path = Path(path)
    try:
        return ProposalReport.from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"not a proposal report: {exc}", where=path,
                        fix="point at a report.json written by labelfactory report") from None


# --------------------------------------------------------------------------- tables


def _f(x: float, digits: int = 3) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _deg(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{math.degrees(x):.1f}"


def _bin_labels() -> list[str]:
    edges = list(DISTANCE_EDGES)
    return [f"{a:g}-{b:g} m" for a, b in zip(edges[:-1], edges[1:])] + [f"{edges[-1]:g}+ m"]


def summary_tables(report: ProposalReport) -> list[tuple[str, list[str], list[list[str]]]]:
    """The report's tables as ``(caption, header, rows)`` of strings (Markdown and rich share them)."""
    ths = [f"{t:g}" for t in CENTER_THS]
    ious = [f"{t:g}" for t in IOU_THS]
    ap_head = ["AP", *[f"AP@{t}m" for t in ths], *[f"AP@IoU{t}" for t in ious], "P@2m", "R@2m"]
    err_head = ["TP@2m", "ATE m", "1-IoU_al", "|dl| m", "|dw| m", "|dh| m", "yaw° (2π)", "yaw° (π)"]

    def ap_cells(q) -> list[str]:
        return [_f(q.ap), *[_f(q.ap_center[t]) for t in ths], *[_f(q.ap_iou[t]) for t in ious],
                _f(q.precision), _f(q.recall)]

    def err_cells(q) -> list[str]:
        return [_f(q.trans_err, 2), _f(q.scale_err), *[_f(v, 2) for v in q.size_abs_err],
                _deg(q.yaw_err), _deg(q.yaw_err_pi)]

    groups = [report.groups[g] for g in GROUPS if g in report.groups]
    tables = [
        ("Groups (means over classes with GT)", ["group", "classes", "GT", "proposals", *ap_head, "AR@100", "AR@1000"],
         [[g.name, ", ".join(g.classes) or "–", str(g.num_gt), str(g.num_proposals), *ap_cells(g),
           _f(g.ar.get("100", math.nan)), _f(g.ar.get("1000", math.nan))] for g in groups]),
        ("Per class: AP and precision/recall", ["class", "group", "GT", "proposals", *ap_head],
         [[c.name, c.group, str(c.num_gt), str(c.num_proposals), *ap_cells(c)] for c in report.classes]),
        ("Errors of the 2 m matches (means over matched boxes)", ["class", *err_head],
         [[c.name, str(c.num_tp), *err_cells(c)] for c in report.classes]
         + [[f"[{g.name}]", "", *err_cells(g)] for g in groups]),
        ("Class-agnostic recall at 3D IoU (top-K proposals per frame; "
         f"AR = mean over IoU {AR_IOU_THS[0]:g}..{AR_IOU_THS[-1]:g})",
         ["group", "K", "AR", *[f"R@{t:g}" for t in AR_IOU_THS]],
         [[g.name, k, _f(g.ar[k]), *[_f(v, 2) for v in g.ar_by_iou[k]]] for g in groups for k in g.ar]),
        ("Recall at 2 m by distance from the LiDAR (recall, GT count)", ["group", *_bin_labels()],
         [[g.name, *[f"{_f(r, 2)} ({n})" for r, n in zip(g.recall_by_distance, g.gt_by_distance)]] for g in groups]),
    ]
    return tables


def _header_lines(report: ProposalReport) -> list[str]:
    split = report.split
    lines = [
        f"Detector: {report.detector}",
        f"Split: {split['name']} (seen: {', '.join(split['seen'])}; unseen: {', '.join(split['unseen'])})",
        f"Frames: {report.num_frames}; GT boxes evaluated: {report.num_gt}; proposals: {report.num_proposals}",
    ]
    left_out = {k: v for k, v in report.counts.items() if v}
    if left_out:
        lines.append("Left out: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in left_out.items()))
    cr = report.settings.get("class_range_m")
    lines.append("Class ranges (m): " + (", ".join(f"{k} {v:g}" for k, v in cr.items()) if cr else "none (all distances)"))
    return lines


def markdown_report(report: ProposalReport, title: str, links: dict[str, Path] | None = None) -> str:
    """The report as Markdown; ``links``: ``{kind: relative path}`` of the PNGs to embed."""
    links = links or {}
    out = [f"# {title}", ""]
    if is_simulated(report.detector, report.notes):
        out += [f"> ## ⚠ {SIMULATED_BANNER}", ">",
                "> The 2D detections behind these proposals were simulated (derived from GT), not produced by a real "
                "detector: the numbers measure the lifting, not open-world detection.", ""]
    out += [f"- {line}" for line in _header_lines(report)]
    if report.notes:
        out += ["", "Notes:", *[f"- {n}" for n in report.notes]]
    for caption, head, rows in summary_tables(report):
        out += ["", f"## {caption}", "", markdown_table(head, rows)]
    if "recall_vs_distance" in links:
        out += ["", "## Recall vs distance", "", f"![recall vs distance]({links['recall_vs_distance'].as_posix()})"]
    if "bev" in links and report.example is not None:
        out += ["", f"## Example frame {report.example.frame_id}", "",
                f"GT in green, proposals coloured by source (top {len(report.example.boxes)} by score).", "",
                f"![BEV]({links['bev'].as_posix()})"]
    embeds = [p for k, p in links.items() if k.startswith("embed_")]
    if embeds:
        out += ["", "## Frames", ""] + [f"![{p.stem}]({p.as_posix()})" for p in embeds]
    out += ["", "## Method", "",
            "Matching and AP: labelfactory.eval (nuscenes-devkit greedy matching by descending score, 101-point AP "
            f"clipped at recall {report.settings['min_recall']} and precision {report.settings['min_precision']}); "
            "3D-IoU matching uses distance 1 - IoU (a match needs IoU > t). P@2m / R@2m: final precision and maximum "
            "recall over all proposals. Errors: plain means over the 2 m matches; 1-IoU_al is 1 - IoU of the boxes "
            "aligned at a common centre and heading. GT with 0 points is left out, as in the devkit. Group values are "
            "means over the group's classes with GT; AR and recall-by-distance pool the group's GT boxes.", ""]
    return "\n".join(out)


def print_report(report: ProposalReport, title: str, notes: Sequence[str] = (), console=None) -> None:
    """Print the report's tables to the terminal with rich."""
    from rich.console import Console
    from rich.markup import escape
    from rich.panel import Panel
    from rich.table import Table

    console = console or Console()
    merged_notes = list(dict.fromkeys([*report.notes, *notes]))
    console.rule(f"[bold]{title}")
    if is_simulated(report.detector, merged_notes):
        console.print(Panel(f"[bold white on red] {SIMULATED_BANNER} [/]  the 2D detections were simulated, "
                            "not a real detector", border_style="red"))
    for line in _header_lines(report):
        console.print(escape(line))
    for n in merged_notes:
        console.print(f"note: {escape(n)}")
    for caption, head, rows in summary_tables(report):
        table = Table(title=escape(caption), header_style="bold")
        for i, h in enumerate(head):
            table.add_column(escape(h), justify="left" if i == 0 else "right", no_wrap=i == 0)
        for r in rows:
            table.add_row(*map(escape, r))
        console.print(table)


# --------------------------------------------------------------------------- PNGs


def plot_recall_vs_distance(report: ProposalReport, out_png: str | Path, title: str = "") -> Path:
    """Line plot of recall at 2 m per distance bin, one line per group, GT counts annotated."""
    out_png = Path(out_png)
    labels = _bin_labels()
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    for g in GROUPS:
        if g not in report.groups:
            continue
        q = report.groups[g]
        y = np.array(q.recall_by_distance, dtype=np.float64)
        color = "#{:02x}{:02x}{:02x}".format(*GROUP_COLORS[g])
        ax.plot(x, y, marker="o", color=color, linewidth=1.8, label=f"{g} ({q.num_gt} GT)")
        for xi, yi, n in zip(x, y, q.gt_by_distance):
            if math.isfinite(yi):
                ax.annotate(str(n), (xi, yi), textcoords="offset points", xytext=(0, 6), ha="center",
                            fontsize=7, color=color)
    ax.set_xticks(x, labels)
    ax.set_ylim(0.0, 1.08)
    ax.set_xlabel("distance of the GT box from the LiDAR")
    ax.set_ylabel("recall at 2 m (class-aware)")
    ax.set_title(title + ("\n" if title else "") + "recall vs distance (numbers: GT boxes per bin)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png
