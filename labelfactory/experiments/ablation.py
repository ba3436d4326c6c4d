"""``labelfactory experiment ablation``: which labels make the student see unseen classes?

The same student (config ``student`` section, ``train`` and ``model``) is trained in six
variants that differ only in their unseen-class supervision:

(a) seen GT only, (b) seen GT + GBS pseudo labels, (c) seen GT + the fused pool (``track``
passing its rows through), (d) (c) + HPD, (e) (d) on the tracked pool (the run's final pool:
``track`` sizes, headings, velocities and gap boxes), and the upper bound (o), the oracle: the
GT of every class, unseen included (``student.labels = "all_gt"``, not open-world). Each row's
``AP_unseen / AP_unseen(o)`` says how much of the oracle's unseen-class AP its labels reach.
Variants (c) and (d) recompute ``track`` in their own directory with ``track.enabled = false``
(seconds: it passes rows through).

Layout: the base run (``run.dir``) computes every stage the student needs once (ingest, detect2d,
gbs, match, teacher, refine, teacher_heatmaps, fuse). Each variant is its own run directory ``<run.dir>/ablation/<variant>/`` whose
shared stage directories are hard links of the base run's (``cp -al``: manifests name files
relative to their stage directory, so the runner finds them fresh), and whose config differs only
in the variant's ``student`` keys; the runner then trains that student and runs ``predict``. A
rerun reuses whatever is fresh. Each variant is scored with the devkit-exact nuScenes metric on
the held-out scenes only (training never sees them); wall time and peak resident memory of each
variant are measured. Each variant's summary carries mAP, NDS, AP_seen, AP_unseen, the
mean velocity and attribute errors ``mAVE`` / ``mAAE`` (errors in m/s and 1 - accuracy, not x100)
and ``AP_unseen_vs_oracle`` (None when the oracle did not run or its AP_unseen is 0 or NaN).
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from labelfactory.config import apply_overrides, config_from_dict, config_to_dict
from labelfactory.eval.nuscenes import DetectionMetrics
from labelfactory.eval.run import eval_tables
from labelfactory.eval.tables import comparison_table
from labelfactory.report.pool import held_out_frames
from labelfactory.runtime.runner import Runner
from labelfactory.store.run import RunStore

#: Stages a variant recomputes; every other stage is shared with the base run.
VARIANT_STAGES: tuple[str, ...] = ("student", "predict")


#: The name of the upper-bound variant, whose AP_unseen the others are divided by.
ORACLE = "o_oracle"


@dataclass(frozen=True)
class Variant:
    """One row of the ablation: a directory ``name``, a table ``label`` and ``student`` overrides."""

    name: str
    label: str
    overrides: tuple[str, ...]


#: The rows, the oracle last. (b) takes the GBS boxes as lifted: no step of the fusion (in particular not
#: fuse's removal of unseen-class boxes lying on seen GT), so that (b) -> (c) measures the fusion.
VARIANTS: tuple[Variant, ...] = (
    Variant("a_seen_gt", "(a) seen GT", ('student.labels="seen_gt"', "student.model.hpd.enabled=false")),
    Variant("b_gbs", "(b) + GBS", ('student.labels="gbs"', "student.max_seen_overlap=1.0", "student.model.hpd.enabled=false")),
    Variant("c_pool", "(c) + fused pool", ('student.labels="pool"', "student.model.hpd.enabled=false", "track.enabled=false")),
    Variant("d_pool_hpd", "(d) + pool + HPD", ('student.labels="pool"', "student.model.hpd.enabled=true", "track.enabled=false")),
    Variant("e_track", "(e) + pool + HPD + track", ('student.labels="pool"', "student.model.hpd.enabled=true")),
    Variant(ORACLE, "(o) oracle: all-class GT", ('student.labels="all_gt"', "student.model.hpd.enabled=false")),
)
#: Extra rows, run on request: (b') GBS boxes minus those on seen GT (fuse's overlap filter alone).
EXTRA_VARIANTS: tuple[Variant, ...] = (
    Variant("b_gbs_filtered", "(b') + GBS off seen GT", ('student.labels="gbs"', "student.model.hpd.enabled=false")),
)


@dataclass
class VariantResult:
    variant: Variant
    run_dir: Path
    metrics: DetectionMetrics
    seconds: float
    peak_rss_mb: float
    student_info: dict = field(default_factory=dict)
    #: student and predict were fresh (a rerun): ``seconds`` and ``peak_rss_mb`` are those of the check, not of training.
    reused: bool = False


@dataclass
class AblationResult:
    """All variants, the comparison table (Markdown) and where it was written."""

    results: list[VariantResult]
    markdown: str
    summary: dict
    paths: dict[str, Path]


class PeakMemory:
    """Peak resident set size (MiB) of this process while the block runs (sampled every 0.2 s)."""

    def __init__(self, interval: float = 0.2):
        self.interval, self.peak = interval, 0.0
        self._stop = threading.Event()

    @staticmethod
    def rss_mb() -> float:
        try:
            with open("/proc/self/statm") as fh:
                return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        except (OSError, ValueError):  # not Linux: fall back to the process-lifetime peak
            import resource

            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def _watch(self) -> None:
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, self.rss_mb())

    def __enter__(self) -> "PeakMemory":
        self.peak = self.rss_mb()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.rss_mb())


def variant_config(config, variant: Variant, run_dir: Path):
    data = apply_overrides(config_to_dict(config), [*variant.overrides, f'run.dir="{run_dir}"'])
    return config_from_dict(data)


def _run(config, console=None, stages: tuple[str, ...] | None = None, **selection) -> bool:
    """Run the selection; True when no shard of ``stages`` (default: all it ran) was computed."""
    runner = Runner(config, console=console)
    try:
        results = runner.run(**selection)
    finally:
        runner.close()
    return all(r.computed == 0 for r in results if stages is None or r.stage in stages)


def shared_stages(runner: Runner) -> list[str]:
    """The stages the student needs, minus the variant stages: what every variant shares."""
    return [n for n in runner.upstream_closure("student") if n not in VARIANT_STAGES]


def run_ablation(config, variants: tuple[Variant, ...] = VARIANTS, out_dir: Path | None = None,
                 console=None) -> AblationResult:
    """Run the base pipeline, then every variant; evaluate on held-out scenes; write
    ``ablation.md`` / ``ablation.json`` to ``out_dir`` (default ``<run>/reports/ablation``)."""
    base = Path(config.run.dir).resolve()
    shared = shared_stages(Runner(config, console=console))
    t0 = time.time()
    with PeakMemory() as base_mem:
        base_reused = _run(config, console, only=shared)
    base_seconds = time.time() - t0
    base_store = RunStore(base)
    frames_tbl = base_store.read_table("ingest")
    frames = held_out_frames(frames_tbl, config.holdout)
    split = config.classes.split_obj()
    results = []
    for variant in variants:
        vstore = base_store.experiment_store("ablation", variant.name)
        for name in shared:
            vstore.share_stage(base_store, name)
        vdir = vstore.root
        vcfg = variant_config(config, variant, vdir)
        t0 = time.time()
        with PeakMemory() as mem:
            # shared stages are fresh links (c and d recompute their pass-through track); student and predict run
            reused = _run(vcfg, console, VARIANT_STAGES, until="predict")
        seconds = time.time() - t0
        metrics = eval_tables(frames_tbl, vstore.read_table("predict"), frames, config.dataset)
        info = vstore.read_artifact_info("student")
        results.append(VariantResult(variant, vdir, metrics, seconds, mem.peak, info, reused))
    table = comparison_table({r.variant.label: r.metrics for r in results}, split)
    md = _markdown(config, results, table, len(frames), base_seconds, base_mem.peak, base_reused)
    summary = _summary(config, results, len(frames), base_seconds, base_mem.peak, base_reused)
    out_dir = Path(out_dir or base_store.reports_dir("ablation"))
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out_dir / "ablation.md", "json": out_dir / "ablation.json"}
    paths["markdown"].write_text(md)
    paths["json"].write_text(json.dumps(summary, indent=1) + "\n")
    return AblationResult(results, md, summary, paths)


def _num(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def oracle_ratios(results: list[VariantResult], split) -> dict[str, float | None]:
    """``{variant name: AP_unseen / AP_unseen(oracle)}``; None for every row without a finite
    positive oracle AP_unseen (the oracle not among ``results``, or it scored 0 / NaN)."""
    oracle = next((r.metrics.ap_unseen(split) for r in results if r.variant.name == ORACLE), None)
    ok = oracle is not None and math.isfinite(oracle) and oracle > 0
    return {r.variant.name: _num(r.metrics.ap_unseen(split) / oracle) if ok else None for r in results}


def _summary(config, results: list[VariantResult], frames: int, base_seconds: float, base_peak: float,
             base_reused: bool = False) -> dict:
    split = config.classes.split_obj()
    ratios = oracle_ratios(results, split)
    return {
        "run": str(config.run.dir), "split": split.name, "unseen": list(split.unseen), "val_frames": frames,
        "base": {"seconds": round(base_seconds, 1), "peak_rss_mb": round(base_peak, 1), "reused": base_reused},
        "variants": [{
            "name": r.variant.name, "label": r.variant.label, "run_dir": str(r.run_dir),
            "mAP": _num(r.metrics.mean_ap), "NDS": _num(r.metrics.nd_score), "AP_seen": _num(r.metrics.ap_seen(split)),
            "AP_unseen": _num(r.metrics.ap_unseen(split)), "AP_unseen_vs_oracle": ratios[r.variant.name],
            "mAVE": _num(r.metrics.tp_errors["vel_err"]), "mAAE": _num(r.metrics.tp_errors["attr_err"]),
            "per_class_AP": {c: _num(v) for c, v in r.metrics.mean_dist_aps.items()},
            "seconds": round(r.seconds, 1), "peak_rss_mb": round(r.peak_rss_mb, 1), "reused": r.reused,
            "train_frames": r.student_info.get("train_frames"), "unseen_targets": r.student_info.get("unseen_targets"),
        } for r in results],
    }


def _fmt(value: float | None) -> str:
    return "n/a" if _num(value) is None else f"{value:.3f}"


def _cost(seconds: float, peak: float, reused: bool) -> str:
    """The wall time and peak RSS cells; a reused step's are those of checking it, so they say so."""
    return f"{seconds:.0f} (reused) | {peak:.0f} (reused)" if reused else f"{seconds:.0f} | {peak:.0f}"


def _markdown(config, results: list[VariantResult], table: str, frames: int, base_seconds: float, base_peak: float,
              base_reused: bool = False) -> str:
    split = config.classes.split_obj()
    ratios = oracle_ratios(results, split)
    lines = [f"# Open-world ablation: {config.run.dir}", "",
             f"Split {split.name} (unseen: {', '.join(split.unseen)}); nuScenes metrics (devkit-exact) on {frames} "
             "held-out frames; values x100.", "", table, "",
             "mAVE (m/s) and mAAE (1 - attribute accuracy) are errors, not x100; AP_unseen / oracle is "
             "AP_unseen over the oracle's (o), n/a without it.", "",
             "| variant | mAVE | mAAE | AP_unseen / oracle | train frames | unseen targets | wall time (s) | peak RSS (MiB) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r.variant.label} | {_fmt(r.metrics.tp_errors['vel_err'])} | {_fmt(r.metrics.tp_errors['attr_err'])} | "
              f"{_fmt(ratios[r.variant.name])} | {r.student_info.get('train_frames')} | {r.student_info.get('unseen_targets')} | "
              f"{_cost(r.seconds, r.peak_rss_mb, r.reused)} |" for r in results]
    lines += ["", f"Shared stages (ingest ... fuse, teacher_heatmaps): {base_seconds:.0f} s, peak RSS {base_peak:.0f} MiB"
              + (" (reused: the time of checking them)." if base_reused else ".")]
    if any(r.reused for r in results):
        lines.append("A row marked reused trained in an earlier call; its training time is in that call's report.")
    return "\n".join(lines) + "\n"
