"""The per-step loss log of a training (``<work_dir>/history.jsonl``) and its compact summary."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

HISTORY_FILE = "history.jsonl"


class HistoryLog:
    """Per-step training losses appended to ``<work_dir>/history.jsonl``.

    A crashed run may have logged steps past its last checkpoint; the resumed run logs them again
    and :meth:`read` keeps the last record of each step, so the history equals that of an
    uninterrupted run.
    """

    def __init__(self, work_dir: Path):
        self.path = Path(work_dir) / HISTORY_FILE

    def __call__(self, step: int, parts: dict[str, float]) -> None:
        with open(self.path, "a") as fh:
            fh.write(json.dumps({"step": int(step), **{k: float(v) for k, v in parts.items()}}) + "\n")

    def read(self) -> list[dict[str, float]]:
        if not self.path.exists():
            return []
        by_step: dict[int, dict] = {}
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # a line cut short by a crash
                continue
            by_step[int(rec["step"])] = rec
        return [by_step[s] for s in sorted(by_step)]


def history_summary(history: list[dict[str, float]], every: int = 10) -> dict:
    """Compact loss curve: the mean of each block of ``every`` steps, per loss part."""
    blocks = []
    for start in range(0, len(history), max(every, 1)):
        block = history[start : start + every]
        keys = sorted({k for h in block for k in h if k != "step"})
        blocks.append({"step": int(block[-1]["step"]) + 1,
                       **{k: round(float(np.mean([h[k] for h in block if k in h])), 5) for k in keys}})
    return {"steps": len(history), "every": every, "blocks": blocks}
