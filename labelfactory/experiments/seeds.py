"""``labelfactory experiment seeds``: a learned result over several seeds, as mean ± spread.

At a fixed thread count a learned stage's output is a function of its config and seeds
(:mod:`labelfactory.models.threads`), but one seed's number does not say which differences are
noise. For each seed ``s`` every :data:`SEED_KEYS` key is set to ``s`` (model initialisation and
batch order of the teacher and the student) and the run's *learned* stages — the fit stages and
every stage downstream of one — are run again in a nested run ``<run.dir>/seeds/seed-<s>/``,
which shares the other stages' shards with the run (hard links, ``RunStore.share_stage``). The
seed the run trains with itself (every key equal to ``s``) is the run itself. Then a registered
report (:data:`SEED_REPORTS`: ``pool``, the label-pool report, one row per source; ``ablation``,
the student ablation, one row per variant) runs on each seed's run, and every cell is reported as
the mean and the sample standard deviation over the seeds (each seed's value is in the JSON).
"""

from __future__ import annotations

import json
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

from labelfactory.errors import ConfigError
from labelfactory.experiments.ablation import Variant, run_ablation, shared_stages, variant_config
from labelfactory.runtime.runner import Runner
from labelfactory.store.run import RunStore

#: The seeds of the learned stages: model initialisation (``<stage>.seed``) and batch order
#: (``<stage>.train.seed``) of the teacher and the student.
SEED_KEYS: tuple[str, ...] = ("teacher.seed", "teacher.train.seed", "student.seed", "student.train.seed")

Rows = dict[str, dict[str, float | None]]


@dataclass(frozen=True)
class SeedReport:
    """A report run on each seed's run: ``targets(runner)`` are the stages it reads (brought up to
    date first), ``rows(config)`` its ``{row: {metric: value}}`` on that run; cells are shown times
    ``scale`` with ``digits`` decimals, except the metrics of ``formats`` (``{metric: (scale,
    digits)}``, e.g. errors shown as they are next to percentages)."""

    targets: Callable[[Runner], list[str]]
    rows: Callable[[object], Rows]
    metrics: tuple[str, ...]
    scale: float = 1.0
    digits: int = 3
    formats: Mapping[str, tuple[float, int]] = field(default_factory=dict)


def _pool_rows(config) -> Rows:
    from labelfactory.report.pool import pool_report

    _, result = pool_report(config)
    return {r["source"]: r for r in result["sources"]}


def _ablation_rows(config) -> Rows:
    summary = run_ablation(config).summary
    return {v["label"]: v for v in summary["variants"]}


#: The reports ``experiment seeds`` can spread, by name.
SEED_REPORTS: dict[str, SeedReport] = {
    "pool": SeedReport(lambda runner: [n for n in ("gbs", "refine", "fuse", "track") if n in runner.stages], _pool_rows,
                       ("AP", "AP@2m", "recall@2m", "precision@2m", "center_err", "scale_err", "yaw_err")),
    "ablation": SeedReport(shared_stages, _ablation_rows,
                           ("mAP", "NDS", "AP_seen", "AP_unseen", "AP_unseen_vs_oracle", "mAVE", "mAAE"), scale=100.0, digits=1,
                           formats={"AP_unseen_vs_oracle": (1.0, 2), "mAVE": (1.0, 3), "mAAE": (1.0, 3)}),
}


@dataclass
class SeedsResult:
    """Each seed's run directory, the spread table (Markdown), its JSON form and where both went."""

    runs: dict[int, Path]
    markdown: str
    summary: dict
    paths: dict[str, Path]


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"`` -> ``[0, 1, 2]``; at least two distinct integers (a spread needs two)."""
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"seeds {text!r} are not comma-separated integers", where="--seeds",
                          fix="write e.g. --seeds 0,1,2") from None
    if len(set(seeds)) < 2 or len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds {text!r}: a spread needs at least two distinct seeds", where="--seeds",
                          fix="write e.g. --seeds 0,1,2")
    return seeds


def learned_stages(runner: Runner) -> set[str]:
    """The fit stages and every stage downstream of one (their outputs move with the seeds)."""
    learned: set[str] = set()
    for name in runner.dag.order:
        stage = runner.stages[name]
        if stage.kind == "fit" or any(i in learned for i in stage.inputs):
            learned.add(name)
    return learned


def _seed_of(config) -> int | None:
    """The one seed every :data:`SEED_KEYS` key of ``config`` has, or None when they differ."""
    values = set()
    for key in SEED_KEYS:
        node = config
        for part in key.split("."):
            node = getattr(node, part)
        values.add(node)
    return values.pop() if len(values) == 1 else None


def _run(config, console, only: list[str]) -> None:
    runner = Runner(config, console=console)
    try:
        runner.run(only=only)
    finally:
        runner.close()


def seed_configs(config, seeds: list[int], targets: list[str], console=None) -> dict[int, object]:
    """The config of each seed's run (module doc), with ``targets`` and their upstream stages up to
    date in it; the unlearned ones are computed once, in the run itself, and shared."""
    runner = Runner(config, console=console)
    needed = [n for n in runner.dag.order if any(n in runner.upstream_closure(t) for t in targets)]
    learned = learned_stages(runner)
    shared = [n for n in needed if n not in learned]
    if shared:
        _run(config, console, shared)
    base = RunStore(Path(config.run.dir))
    out = {}
    for seed in seeds:
        if _seed_of(config) == seed:
            out[seed] = config
        else:
            store = base.experiment_store("seeds", f"seed-{seed}")
            for name in shared:
                store.share_stage(base, name)
            variant = Variant(f"seed-{seed}", f"seed {seed}", tuple(f"{key}={seed}" for key in SEED_KEYS))
            out[seed] = variant_config(config, variant, store.root)
        _run(out[seed], console, needed)
    return out


def spread(per_seed: dict[int, Rows], metrics: tuple[str, ...]) -> dict:
    """``{row: {metric: {"mean", "sd", "n", "values": {seed: value}}}}`` over the seeds that have a
    finite value (sd: sample standard deviation; 0 for one value; mean and sd None for none)."""
    rows = list(dict.fromkeys(r for table in per_seed.values() for r in table))
    out: dict = {}
    for row in rows:
        out[row] = {}
        for metric in metrics:
            values = {s: _finite(table.get(row, {}).get(metric)) for s, table in per_seed.items()}
            finite = [v for v in values.values() if v is not None]
            out[row][metric] = {
                "mean": statistics.fmean(finite) if finite else None,
                "sd": statistics.stdev(finite) if len(finite) > 1 else (0.0 if finite else None),
                "n": len(finite), "values": {str(s): v for s, v in values.items()},
            }
    return out


def _finite(value) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def spread_markdown(table: dict, metrics: tuple[str, ...], scale: float, digits: int,
                    formats: Mapping[str, tuple[float, int]] | None = None) -> list[str]:
    """The :func:`spread` table as Markdown rows, each cell ``mean ± sd`` times ``scale`` with
    ``digits`` decimals, or with the ``(scale, digits)`` of its metric in ``formats``."""

    def cell(c: dict, metric: str) -> str:
        if c["mean"] is None:
            return "n/a"
        k, d = (formats or {}).get(metric, (scale, digits))
        return f"{c['mean'] * k:.{d}f} ± {c['sd'] * k:.{d}f}"

    lines = ["| row | " + " | ".join(metrics) + " |", "|---|" + "---:|" * len(metrics)]
    lines += ["| " + row + " | " + " | ".join(cell(cells[m], m) for m in metrics) + " |" for row, cells in table.items()]
    return lines


def run_seeds(config, report: str, seeds: list[int], out_dir: Path | None = None, console=None) -> SeedsResult:
    """Run ``report`` (a :data:`SEED_REPORTS` name) on each seed's run and write the spread table
    (``<report>_seeds.md`` / ``.json``) to ``out_dir`` (default ``<run>/reports/seeds``)."""
    if report not in SEED_REPORTS:
        raise ConfigError(f"no seed report {report!r}", where="report", fix=f"use one of {', '.join(SEED_REPORTS)}")
    spec = SEED_REPORTS[report]
    configs = seed_configs(config, seeds, spec.targets(Runner(config, console=console)), console)
    per_seed = {s: spec.rows(cfg) for s, cfg in configs.items()}
    table = spread(per_seed, spec.metrics)
    scaled = "" if spec.scale == 1 else f" x{spec.scale:g}" + (f" (not {', '.join(spec.formats)})" if spec.formats else "")
    md = "\n".join([f"# {report} over seeds {', '.join(map(str, seeds))}: {config.run.dir}", "",
                    f"Mean ± sample standard deviation over {len(seeds)} seeds of {', '.join(SEED_KEYS)}{scaled}; "
                    "each seed's run: " + ", ".join(f"{s}: {configs[s].run.dir}" for s in seeds) + ".", "",
                    *spread_markdown(table, spec.metrics, spec.scale, spec.digits, spec.formats)]) + "\n"
    summary = {"report": report, "run": str(config.run.dir), "seeds": seeds, "seed_keys": list(SEED_KEYS),
               "runs": {str(s): str(c.run.dir) for s, c in configs.items()}, "rows": table}
    out_dir = Path(out_dir or RunStore(Path(config.run.dir)).reports_dir("seeds"))
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out_dir / f"{report}_seeds.md", "json": out_dir / f"{report}_seeds.json"}
    paths["markdown"].write_text(md)
    paths["json"].write_text(json.dumps(summary, indent=1) + "\n")
    return SeedsResult({s: Path(c.run.dir) for s, c in configs.items()}, md, summary, paths)
