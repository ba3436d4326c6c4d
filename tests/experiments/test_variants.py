"""The ablation's variants differ only in the student's supervision: (c)/(d) on the fused pool
(track passing rows through), (e) on the tracked pool."""

from __future__ import annotations

from pathlib import Path

from labelfactory.config import load_config
from labelfactory.experiments import VARIANTS
from labelfactory.experiments.ablation import VariantResult, oracle_ratios, variant_config


def test_c_and_d_train_on_the_untracked_pool_and_e_on_the_tracked_one(tmp_path):
    base = load_config(None)
    by_name = {v.name: variant_config(base, v, tmp_path / v.name) for v in VARIANTS}
    assert [v.name for v in VARIANTS] == ["a_seen_gt", "b_gbs", "c_pool", "d_pool_hpd", "e_track", "o_oracle"]
    assert [cfg.student.labels for cfg in by_name.values()].count("all_gt") == 1  # only the oracle reads unseen GT
    assert by_name["o_oracle"].student.labels == "all_gt" and not by_name["o_oracle"].student.model.hpd.enabled
    assert not by_name["c_pool"].track.enabled and not by_name["d_pool_hpd"].track.enabled
    assert by_name["e_track"].track.enabled
    assert by_name["d_pool_hpd"].student.model.hpd.enabled and by_name["e_track"].student.model.hpd.enabled
    for name, cfg in by_name.items():  # nothing else differs from the base run
        assert cfg.teacher == base.teacher and cfg.fuse == base.fuse, name


class _APUnseen:
    """The one metric ``oracle_ratios`` reads."""

    def __init__(self, value: float):
        self.value = value

    def ap_unseen(self, split) -> float:
        return self.value


def _results(*aps: float) -> list[VariantResult]:
    return [VariantResult(v, Path(v.name), _APUnseen(ap), 0.0, 0.0) for v, ap in zip(VARIANTS[-len(aps):], aps)]


def test_every_row_is_divided_by_the_oracles_ap_unseen():
    split = load_config(None).classes.split_obj()
    assert oracle_ratios(_results(0.1, 0.4), split) == {"e_track": 0.25, "o_oracle": 1.0}
    assert oracle_ratios(_results(0.1, 0.0), split) == {"e_track": None, "o_oracle": None}  # no upper bound to divide by
    assert oracle_ratios(_results(0.1), split) == {"o_oracle": 1.0}
    assert oracle_ratios(_results(0.1, 0.4)[:1], split) == {"e_track": None}  # the oracle did not run
