"""Quality reports: proposal / label sets scored against full GT (``labelfactory report proposals``).

:func:`proposal_report` computes (matching and AP from :mod:`labelfactory.eval`);
:func:`write_report` writes Markdown, JSON and PNGs; :func:`print_report` prints rich tables.
"""

from labelfactory.report.model import ClassQuality, ExampleFrame, GroupQuality, ProposalReport
from labelfactory.report.proposals import proposal_report
from labelfactory.report.render import SIMULATED_BANNER, is_simulated, print_report, read_report, write_report

__all__ = [
    "SIMULATED_BANNER",
    "ClassQuality",
    "ExampleFrame",
    "GroupQuality",
    "ProposalReport",
    "is_simulated",
    "print_report",
    "proposal_report",
    "read_report",
    "write_report",
]
