"""The learning half end to end on the tiny dataset via the Runner: fuse <- refine, eval, pool report, ablation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import pyarrow.compute as pc

from labelfactory.eval.run import eval_stage
from labelfactory.experiments import VARIANTS, run_ablation
from labelfactory.report.pool import pool_report, rectify_all_classes, val_frames
from labelfactory.geometry.boxes import BOX_COLUMNS
from labelfactory.stages import all_stages
from labelfactory.store.shards import read_stage
from tests.learning.conftest import VAL_SCENE, link_run


def test_stage_registry_order_puts_every_stage_after_its_inputs():
    stages = all_stages()
    names = list(stages)
    assert {"teacher", "refine", "teacher_heatmaps", "fuse", "student", "predict"} <= set(names)
    for name, stage in stages.items():
        assert all(names.index(i) < names.index(name) for i in stage.inputs), name


def test_fuse_consumes_refine(chain_run):
    cfg, run_dir = chain_run
    refine = {r["label_id"]: r for r in read_stage(run_dir / "refine").to_pylist()}
    fuse = read_stage(run_dir / "fuse")
    pseudo = fuse.filter(pc.not_equal(fuse["source"], "gt")).to_pylist()
    from_teacher = [r for r in pseudo if r["source"] in ("local", "global")]
    assert from_teacher, "the pool takes teacher boxes"
    for row in from_teacher:
        src = refine[row["label_id"].removeprefix("pool:")]
        assert (src["frame_id"], src["class_name"], src["source"], src["parents"]) == \
               (row["frame_id"], row["class_name"], row["source"], row["parents"])
        assert math.isclose(src["x"], row["x"]) and math.isclose(src["score"], row["score"])


def test_eval_frame_sets_say_what_was_scored(chain_run, tmp_path):
    cfg, run_dir = chain_run
    ingest = read_stage(run_dir / "ingest")
    held = val_frames(ingest, cfg.holdout)
    by_ids, _ = eval_stage(cfg, "predict", tmp_path / "ids", frames=held)
    by_set, paths = eval_stage(cfg, "predict", tmp_path / "set", frame_set="heldout")
    assert by_set.mean_ap == by_ids.mean_ap and by_set.nd_score == by_ids.nd_score
    md = paths["markdown"].read_text()
    assert f"Scored frames: the {len(held)} of {ingest.num_rows} frames of held-out scenes" in md
    assert json.loads(paths["json"].read_text())["frames"] == "heldout"
    _, paths = eval_stage(cfg, "predict", tmp_path / "all", frame_set="all")
    train = ingest.num_rows - len(held)
    assert f"all {ingest.num_rows} ({len(held)} of held-out scenes, {train} of training scenes" in paths["markdown"].read_text()
    _, paths = eval_stage(cfg, "predict", tmp_path / "train", frame_set="train")
    assert f"the {train} of {ingest.num_rows} frames of training scenes" in paths["markdown"].read_text()


def test_eval_frame_set_errors_name_the_fix(chain_run, tmp_path):
    import pytest

    from labelfactory.errors import ConfigError

    cfg, _ = chain_run
    with pytest.raises(ConfigError, match="no frame set 'val'"):
        eval_stage(cfg, "predict", tmp_path, frame_set="val")
    no_holdout = cfg.model_copy(update={"holdout": cfg.holdout.model_copy(update={"val_scenes": [], "val_fraction": 0.0})})
    with pytest.raises(ConfigError, match="no held-out frames") as err:
        eval_stage(no_holdout, "predict", tmp_path, frame_set="heldout", allow_stale=True)
    assert "holdout.val_scenes" in err.value.fix


def test_eval_and_pool_report_on_held_out_frames(chain_run, tmp_path):
    cfg, run_dir = chain_run
    frames = val_frames(read_stage(run_dir / "ingest"), cfg.holdout)
    assert frames and all(f for f in frames)
    metrics, paths = eval_stage(cfg, "predict", tmp_path / "eval", frames=frames)
    assert 0.0 <= metrics.mean_ap <= 1.0 and paths["markdown"].exists()
    md, result = pool_report(cfg, tmp_path / "pool")
    assert [r["source"] for r in result["sources"]] == ["gbs", "local", "global", "fused", "pool"]  # pool: track ran
    assert set(result["columns"]) == {"gbs", "local", "global", "fused", "pool"} and "| pool |" in md
    assert result["frames"] == len(frames) == sum(1 for _ in frames)
    assert (tmp_path / "pool" / "pool.md").read_text() == md and json.loads((tmp_path / "pool" / "pool.json").read_text())
    for row in result["sources"]:
        assert row["AP"] is None or 0.0 <= row["AP"] <= 1.0
    assert "| fused |" in md
    assert "all_class_rectification" in result
    t = result["transfer_calibration"]  # what unseen classes get, and the evidence behind it
    assert t is not None and {"cover_margin", "cover_cap", "top_margin"} <= set(t) and "return cover" in md
    # The all-class pass re-runs the frozen teacher with refine's query set: on unseen classes it
    # reproduces refine's rectified boxes exactly; it also covers the seen classes.
    split = cfg.classes.split_obj()
    every = rectify_all_classes(run_dir, read_stage(run_dir / "ingest"), read_stage(run_dir / "gbs"), frames).to_pandas()
    refine = read_stage(run_dir / "refine").to_pandas()
    refine = refine[(refine.source == "local") & refine.frame_id.isin(frames)].sort_values("label_id")
    seen = every.class_name.map(split.is_seen)
    assert seen.any() and len(refine) > 0
    unseen_rows = every[~seen].sort_values("label_id")
    assert unseen_rows.label_id.tolist() == refine.label_id.tolist()
    np.testing.assert_allclose(unseen_rows[list(BOX_COLUMNS)].to_numpy(), refine[list(BOX_COLUMNS)].to_numpy(), atol=1e-9)

def test_ablation_shares_upstream_and_trains_each_variant(chain_run, tmp_path):
    cfg, run_dir = chain_run
    base = tmp_path / "base"
    shared = [n for n in all_stages() if n not in ("student", "predict")]
    link_run(run_dir, base, shared)
    cfg = cfg.model_copy(deep=True)
    cfg.run.dir = str(base)
    variants = (VARIANTS[0], VARIANTS[3], VARIANTS[-1])
    result = run_ablation(cfg, variants)
    assert [r.variant.name for r in result.results] == ["a_seen_gt", "d_pool_hpd", "o_oracle"]
    for r in result.results:
        assert (r.run_dir / "predict").is_dir() and r.seconds > 0 and r.peak_rss_mb > 0
        # shared stages are hard links of the base run, not recomputed
        part = next((base / "gbs").glob("part-*.parquet"))
        assert (r.run_dir / "gbs" / part.name).stat().st_ino == part.stat().st_ino
    info = [r.student_info for r in result.results]
    assert info[0]["labels"] == "seen_gt" and info[0]["unseen_targets"] == 0
    assert info[1]["labels"] == "pool" and info[1]["hpd"] is True
    summary = json.loads(result.paths["json"].read_text())
    assert [v["name"] for v in summary["variants"]] == ["a_seen_gt", "d_pool_hpd", "o_oracle"]
    assert "(a) seen GT" in result.markdown and VAL_SCENE
    # the oracle trains on the unseen GT (the others do not); every row's AP_unseen over the oracle's
    assert info[2]["labels"] == "all_gt" and info[2]["unseen_targets"] > 0 and info[2]["hpd"] is False
    split = cfg.classes.split_obj()
    oracle = result.results[2].metrics.ap_unseen(split)
    for r, v in zip(result.results, summary["variants"]):
        errors = [r.metrics.tp_errors[m] for m in ("vel_err", "attr_err")]
        assert [v["mAVE"], v["mAAE"]] == [None if math.isnan(e) else e for e in errors], v["name"]
        want = r.metrics.ap_unseen(split) / oracle if oracle > 0 else None
        assert v["AP_unseen_vs_oracle"] == (None if want is None else pytest.approx(want)), v["name"]
    assert "| variant | mAVE | mAAE | AP_unseen / oracle |" in result.markdown
    assert "| (o) oracle: all-class GT | " in result.markdown
    assert not any(r.reused for r in result.results) and "(reused)" not in result.markdown
    again = run_ablation(cfg, variants)  # everything fresh: the cost cells say they are not training's
    assert all(r.reused for r in again.results) and again.markdown.count("(reused)") == 2 * len(variants)
    assert "(reused: the time of checking them)" in again.markdown
    assert [r.metrics.mean_ap for r in again.results] == [r.metrics.mean_ap for r in result.results]
    assert json.loads(again.paths["json"].read_text())["variants"][0]["reused"] is True
