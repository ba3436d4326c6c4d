"""Markdown tables keep their columns (``|`` in a cell is escaped) and tables printed to a pipe
are not hard-wrapped at 80 columns."""

from __future__ import annotations

import re

from labelfactory.classes import SPLITS
from labelfactory.eval.tables import markdown_table
from labelfactory.report import proposal_report, write_report

from .helpers import as_proposals, gt_table


def _cells(line: str) -> list[str]:
    """Cells of one Markdown table row, honouring ``\\|`` escapes (as GitHub renders them)."""
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def test_a_pipe_inside_a_cell_is_escaped():
    text = markdown_table(["class", "|dl| m"], [["car", "0.10"]])
    head, rule, row = text.splitlines()
    assert _cells(head) == ["class", r"\|dl\| m"] and len(_cells(rule)) == 2 and _cells(row) == ["car", "0.10"]


def test_every_row_of_the_report_errors_table_has_as_many_cells_as_its_header(tmp_path):
    gt = gt_table()
    report = proposal_report(gt, as_proposals(gt), SPLITS["novel4"], frames=["f0", "f1", "f2"])
    md = write_report(report, tmp_path, "t", [])["markdown"].read_text().splitlines()
    start = next(i for i, ln in enumerate(md) if "TP@2m" in ln and "ATE m" in ln)
    width = len(_cells(md[start]))
    assert width == 9
    for ln in md[start:]:
        if not ln.startswith("|"):
            break
        assert len(_cells(ln)) == width, ln


def test_tables_to_a_pipe_are_not_wrapped_at_80_columns():
    from rich.table import Table

    from labelfactory import cli

    assert not cli.console.is_terminal  # pytest captures stdout: the case of a pipe or a log file
    table = Table("stage", "why stale")
    table.add_row("teacher", "config changed, " * 12)
    with cli.console.capture() as cap:
        cli.console.print(table)
    lines = cap.get().splitlines()
    assert len(lines) == 5 and max(len(ln) for ln in lines) > 150, lines
