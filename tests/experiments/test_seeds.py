"""experiment seeds: the learned stages rerun per seed in nested runs sharing the unlearned stages,
and every cell of the report as mean ± sample standard deviation over the seeds."""

from __future__ import annotations

import json
import math

import pytest
import torch

from labelfactory.config import load_config
from labelfactory.experiments.seeds import SEED_KEYS, SEED_REPORTS, learned_stages, run_seeds, spread, spread_markdown
from labelfactory.runtime.runner import Runner
from labelfactory.store.run import RunStore
from tests.learning.conftest import tiny_overrides


def test_spread_is_the_mean_and_sample_sd_over_the_seeds_with_a_value():
    per_seed = {0: {"a": {"AP": 0.1, "err": float("nan")}}, 1: {"a": {"AP": 0.3, "err": 2.0}}, 2: {"a": {"AP": 0.2}}}
    table = spread(per_seed, ("AP", "err"))
    assert table["a"]["AP"]["mean"] == pytest.approx(0.2) and table["a"]["AP"]["sd"] == pytest.approx(0.1)
    assert table["a"]["AP"]["values"] == {"0": 0.1, "1": 0.3, "2": 0.2} and table["a"]["AP"]["n"] == 3
    assert table["a"]["err"] == {"mean": 2.0, "sd": 0.0, "n": 1, "values": {"0": None, "1": 2.0, "2": None}}
    assert spread_markdown(table, ("AP", "err"), 100.0, 1)[2] == "| a | 20.0 ± 10.0 | 200.0 ± 0.0 |"
    assert spread_markdown(table, ("AP", "err"), 100.0, 1, {"err": (1.0, 3)})[2] == "| a | 20.0 ± 10.0 | 2.000 ± 0.000 |"


def test_the_ablation_spreads_its_errors_unscaled():
    spec = SEED_REPORTS["ablation"]
    assert {"mAVE", "mAAE", "AP_unseen_vs_oracle"} <= set(spec.metrics) and spec.scale == 100.0
    table = spread({0: {"r": {"mAP": 0.25, "mAVE": 0.8}}, 1: {"r": {"mAP": 0.35, "mAVE": 0.6}}}, ("mAP", "mAVE"))
    assert spread_markdown(table, ("mAP", "mAVE"), spec.scale, spec.digits, spec.formats)[2] == "| r | 30.0 ± 7.1 | 0.700 ± 0.141 |"


def test_learned_stages_are_the_fit_stages_and_their_downstream(make_config):
    learned = learned_stages(Runner(make_config()))
    assert {"teacher", "refine", "fuse", "teacher_heatmaps", "student", "predict", "track"} <= learned
    assert not learned & {"ingest", "detect2d", "gbs", "match", "discovery"}


def test_pool_over_two_seeds_shares_the_unlearned_stages_and_retrains_the_rest(make_config, tmp_path):
    cfg = make_config(*tiny_overrides(), "holdout.val_fraction=0.34", run_dir=tmp_path / "run")
    result = run_seeds(cfg, "pool", [0, 1])
    base, nested = result.runs[0], result.runs[1]
    assert base == tmp_path / "run" and nested == tmp_path / "run" / "seeds" / "seed-1"  # seed 0 is the run itself
    part = next((base / "gbs").glob("part-*.parquet"))
    assert (nested / "gbs" / part.name).stat().st_ino == part.stat().st_ino  # shared, not recomputed
    weights = [torch.load(RunStore(r).artifact_dir("teacher") / "model.pt", weights_only=True)["state_dict"]
               for r in (base, nested)]
    assert any(not torch.equal(weights[0][k], weights[1][k]) for k in weights[0])  # another seed, another teacher
    rows = result.summary["rows"]
    assert list(rows)[:2] == ["gbs", "local"] and "fused" in rows
    assert rows["gbs"]["AP"]["sd"] == 0.0  # GBS learns nothing: the same under every seed
    for seed, run in result.runs.items():  # each seed's value is that run's own pool report
        own = json.loads((RunStore(run).reports_dir("pool") / "pool.json").read_text())
        fused = next(r for r in own["sources"] if r["source"] == "fused")
        got = rows["fused"]["AP"]["values"][str(seed)]
        assert (got is None and fused["AP"] is None) or math.isclose(got, fused["AP"])
    md = result.paths["markdown"].read_text()
    assert md == result.markdown and "| fused | " in md and " ± " in md and ", ".join(SEED_KEYS) in md
    assert json.loads(result.paths["json"].read_text())["seeds"] == [0, 1]


def test_ablation_over_two_seeds_gives_every_variant_a_spread(make_config, tmp_path):
    cfg = make_config(*tiny_overrides(), "holdout.val_fraction=0.34", run_dir=tmp_path / "run")
    result = run_seeds(cfg, "ablation", [3, 4])  # neither is the run's own seed (0): two nested runs
    assert sorted(result.runs.values()) == [tmp_path / "run" / "seeds" / f"seed-{s}" for s in (3, 4)]
    rows = result.summary["rows"]
    assert list(rows) == ["(a) seen GT", "(b) + GBS", "(c) + fused pool", "(d) + pool + HPD", "(e) + pool + HPD + track",
                          "(o) oracle: all-class GT"]
    for seed, run in result.runs.items():  # each seed's variants trained with that seed
        own = json.loads((RunStore(run).reports_dir("ablation") / "ablation.json").read_text())
        assert [v["mAP"] for v in own["variants"]] == [rows[label]["mAP"]["values"][str(seed)] for label in rows]
        variant = load_config(run / "ablation" / "d_pool_hpd" / "config.toml")
        seeds = (variant.teacher.seed, variant.teacher.train.seed, variant.student.seed, variant.student.train.seed)
        assert seeds == (seed,) * 4
    assert "x100" in result.markdown and "| (d) + pool + HPD | " in result.markdown
    assert "| row | mAP | NDS | AP_seen | AP_unseen | AP_unseen_vs_oracle | mAVE | mAAE |" in result.markdown
    for label in rows:  # the errors are measured (finite) and shown unscaled
        assert all(rows[label][m]["n"] == 2 and 0 <= rows[label][m]["mean"] for m in ("mAVE", "mAAE")), label
