"""Config loading, validation messages, overrides and canonical hashes."""

from __future__ import annotations

import pytest

from labelfactory.config import apply_overrides, canonical_hash, load_config, stage_config_hash, write_config
from labelfactory.errors import ConfigError


def test_defaults_validate():
    cfg = load_config(None)
    assert cfg.run.shard_size > 0
    assert cfg.classes.split_obj().name == "novel4"


def test_unknown_key_names_section_and_key(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[run]\nshard_sise = 3\n')
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert "run.shard_sise: unknown key" in str(exc.value)
    assert str(path) in str(exc.value)


def test_mistyped_value_is_reported(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[run]\nshard_size = "many"\n')
    with pytest.raises(ConfigError, match="run.shard_size"):
        load_config(path)


def test_unknown_split_class_is_reported():
    with pytest.raises(Exception, match="unknown class 'lorry'"):
        load_config(None, ['classes.seen=["car", "lorry"]'])


def test_overrides_parse_toml_values():
    data = apply_overrides({}, ["run.shard_size=3", 'run.name="x"', "run.on_error=skip", "classes.seen=['car']"])
    assert data == {"run": {"shard_size": 3, "name": "x", "on_error": "skip"}, "classes": {"seen": ["car"]}}
    with pytest.raises(ConfigError):
        apply_overrides({}, ["novalue"])


def test_missing_file_is_config_error(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")


def test_effective_config_round_trips(tmp_path):
    cfg = load_config(None, ["run.shard_size=5", "classes.split=novel7"])
    write_config(cfg, tmp_path / "config.toml")
    again = load_config(tmp_path / "config.toml")
    assert again.model_dump() == cfg.model_dump()


def test_canonical_hash_ignores_key_order():
    assert canonical_hash({"a": 1, "b": [1, 2]}) == canonical_hash({"b": [1, 2], "a": 1})
    assert canonical_hash({"a": 1}) != canonical_hash({"a": 2})


def test_stage_hash_depends_on_own_section_and_uses_only():
    cfg = load_config(None)
    base = stage_config_hash(cfg, "ingest", ("dataset",))
    assert stage_config_hash(load_config(None, ["run.shard_size=99"]), "ingest", ("dataset",)) == base
    assert stage_config_hash(load_config(None, ["dataset.max_frames=3"]), "ingest", ("dataset",)) != base


def test_partial_sub_model_overrides_only_its_keys(tmp_path):
    """``[teacher.model]`` / ``--set teacher.model.x`` change that key of the stage's model; the
    rest stays the default, which is the model class's own (one default per config)."""
    from labelfactory.models import StudentConfig, TeacherConfig, TrainConfig

    base = load_config(None)
    assert base.teacher.model == TeacherConfig() and base.student.model == StudentConfig()
    assert type(base.teacher.train)() == base.teacher.train and isinstance(base.teacher.train, TrainConfig)
    path = tmp_path / "c.toml"
    path.write_text("[teacher.model]\nlidar = false\n\n[teacher.model.grid]\ncell = 0.8\n")
    cfg = load_config(path, ["student.model.hpd.enabled=false", "teacher.train.steps=7"])
    assert cfg.teacher.model.lidar is False and cfg.teacher.model.grid.cell == 0.8
    expect = base.teacher.model.model_dump() | {"lidar": False, "grid": base.teacher.model.grid.model_dump() | {"cell": 0.8}}
    assert cfg.teacher.model.model_dump() == expect
    assert cfg.student.model.model_dump() == base.student.model.model_dump() | {
        "hpd": base.student.model.hpd.model_dump() | {"enabled": False}}
    assert cfg.teacher.train.model_dump() == base.teacher.train.model_dump() | {"steps": 7}
    assert base.teacher.model.lidar is True and base.teacher.model.grid.cell != 0.8  # the checks can fail
    assert base.teacher.train.checkpoint_every != TrainConfig().checkpoint_every
    with pytest.raises(ConfigError, match="teacher.model.lidr: unknown key"):
        load_config(None, ["teacher.model.lidr=true"])
