"""The ablation's variants differ only in the student's supervision: (c)/(d) on the fused pool
(track passing rows through), (e) on the tracked pool."""

from __future__ import annotations

from labelfactory.config import load_config
from labelfactory.experiments import VARIANTS
from labelfactory.experiments.ablation import variant_config


def test_c_and_d_train_on_the_untracked_pool_and_e_on_the_tracked_one(tmp_path):
    base = load_config(None)
    by_name = {v.name: variant_config(base, v, tmp_path / v.name) for v in VARIANTS}
    assert [v.name for v in VARIANTS] == ["a_seen_gt", "b_gbs", "c_pool", "d_pool_hpd", "e_track"]
    assert not by_name["c_pool"].track.enabled and not by_name["d_pool_hpd"].track.enabled
    assert by_name["e_track"].track.enabled
    assert by_name["d_pool_hpd"].student.model.hpd.enabled and by_name["e_track"].student.model.hpd.enabled
    for name, cfg in by_name.items():  # nothing else differs from the base run
        assert cfg.teacher == base.teacher and cfg.fuse == base.fuse, name
