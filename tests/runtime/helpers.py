"""Helpers of the runtime tests."""

from __future__ import annotations

from labelfactory.runtime.runner import Runner, StageResult


def run_stages(cfg, **selection) -> dict[str, StageResult]:
    """``Runner(cfg).run(**selection)``, closed afterwards; the results by stage name."""
    runner = Runner(cfg)
    try:
        return {r.stage: r for r in runner.run(**selection)}
    finally:
        runner.close()
