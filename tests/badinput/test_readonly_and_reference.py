"""Read-only commands write nothing, defaults have no side effects, status says why, and
``labelfactory config`` is the complete reference (issue 13, sections 3, 4 and 6)."""

from __future__ import annotations

import tomllib

import pytest

from labelfactory.config import HoldoutSection, config_to_dict, holdout_warnings, load_config, stage_config_hash, strip_none
from labelfactory.config_reference import config_reference
from tests.distributed.pipeline import invoke, set_args


def test_status_without_a_config_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = invoke("status")
    assert result.exit_code == 0, result.output
    assert "no dataset yet" in result.output and "labelfactory run" in result.output
    assert list(tmp_path.iterdir()) == [], "status must not generate the synthetic dataset or a run folder"


def test_the_default_run_dir_derives_from_the_run_name():
    assert load_config(None).run.dir == "runs/default"
    assert load_config(None, ['run.name="mine"']).run.dir == "runs/mine"
    assert load_config(None, ['run.name="mine"', 'run.dir="elsewhere"']).run.dir == "elsewhere"
    assert load_config(None).run.dir != load_config("configs/demo.toml").run.dir


UNSET = ["classes.seen", "classes.unseen", "detect2d.file.path", "detect2d.file.image_map", "detect2d.hf.model_path"]


def test_config_prints_every_key_with_its_description_and_parses_back():
    cfg = load_config(None)
    text = config_reference(cfg)
    assert strip_none(config_to_dict(load_config(None))) == strip_none(config_to_dict(
        __import__("labelfactory.config", fromlist=["config_from_dict"]).config_from_dict(tomllib.loads(text))))
    lines = text.splitlines()
    for dotted in UNSET:
        section, key = dotted.rsplit(".", 1)
        start = next(i for i, ln in enumerate(lines) if ln in (f"[{section}]", f"# [{section}]"))  # or another backend's
        at = next(i for i in range(start + 1, len(lines)) if lines[i] == f"# {key} = (not set)")
        assert lines[at - 1].startswith("# ") and len(lines[at - 1]) > 10, f"{dotted} has no description"
    for section in ("run", "classes", "holdout"):
        start = lines.index(f"[{section}]")
        body = lines[start + 1: next(i for i in range(start + 1, len(lines)) if not lines[i])]
        is_key = [not ln.startswith("#") or ln.endswith(" = (not set)") for ln in body]
        keys = [ln.split(" = ")[0].lstrip("# ") for ln, k in zip(body, is_key) if k]
        assert keys == list(type(getattr(cfg, section)).model_fields), section
        for i, k in enumerate(is_key):
            if k:
                assert i > 0 and not is_key[i - 1] and body[i - 1].startswith("# "), f"{section}: {body[i]} has no description"


def test_the_config_command_prints_the_reference():
    result = invoke("config")
    assert result.exit_code == 0, result.output
    assert "# seen = (not set)" in result.output and "# model_path = (not set)" in result.output


# ------------------------------------------------------------------------------------ holdout


def test_val_scenes_are_held_out_and_an_empty_list_keeps_every_cache_key():
    h = HoldoutSection(val_fraction=0.0, val_scenes=["scene-0003"])
    assert h.is_val("scene-0003") and not h.is_val("scene-0001")
    cfg = load_config(None)
    assert cfg.holdout.hash_view() == {"val_fraction": 0.25, "seed": 0}
    with_list = load_config(None, ['holdout.val_scenes=["x"]'])
    assert stage_config_hash(with_list, "teacher", ("holdout",)) != stage_config_hash(cfg, "teacher", ("holdout",))


@pytest.mark.parametrize("holdout, expect", [
    (HoldoutSection(val_fraction=0.0), "0 of 3 scenes are held out"),
    (HoldoutSection(val_fraction=0.0, val_scenes=["a", "b", "c"]), "0 remain for training"),
    (HoldoutSection(val_fraction=0.0, val_scenes=["a", "zz"]), "does not have: zz"),
])
def test_holdout_warnings_name_an_empty_side(holdout, expect):
    lines = holdout_warnings(holdout, ["a", "b", "c"])
    assert any(expect in ln for ln in lines), lines
    assert holdout_warnings(HoldoutSection(val_fraction=0.0, val_scenes=["a"]), ["a", "b", "c"]) == []


def test_holdout_frames_of_each_side_and_an_empty_side_names_the_fix():
    from labelfactory.errors import ConfigError

    h = HoldoutSection(val_fraction=0.0, val_scenes=["b"])
    frames, scenes = ["f1", "f2", "f3", "f4"], ["a", "b", "a", "b"]
    assert h.frames(frames, scenes, "heldout") == ["f2", "f4"]
    assert h.frames(frames, scenes, "train") == ["f1", "f3"]
    with pytest.raises(ConfigError, match="no held-out frames") as err:
        HoldoutSection(val_fraction=0.0).frames(frames, scenes, "heldout")
    assert "holdout.val_scenes" in err.value.fix
    with pytest.raises(ConfigError, match="no training frames") as err:
        HoldoutSection(val_fraction=0.0, val_scenes=["a", "b"]).frames(frames, scenes, "train")
    assert "holdout.val_fraction" in err.value.fix


def test_run_and_status_warn_when_nothing_is_held_out(small_dataset, tmp_path):
    args = [*set_args(tmp_path / "run", small_dataset, 2), "--set", "holdout.val_fraction=0.0"]
    ran = invoke("run", *args, "--until", "ingest")
    assert ran.exit_code == 0, ran.output
    assert "warning: 0 of 2 scenes are held out" in ran.output
    status = invoke("status", *args)
    assert status.exit_code == 0 and "warning: 0 of 2 scenes are held out" in status.output, status.output


# ------------------------------------------------------------------------------------ failures


def test_status_names_why_a_frame_failed(dataset, tmp_path):
    path = dataset.lidar(1)
    path.write_bytes(path.read_bytes()[:-6])
    args = set_args(tmp_path / "run", dataset.root, 2)
    assert invoke("run", *args, "--until", "ingest", "--on-error", "skip").exit_code == 3
    status = invoke("status", *args)
    assert status.exit_code == 0, status.output
    line = next(ln for ln in status.output.splitlines() if ln.startswith("failed: ingest"))
    assert dataset.frame_ids[1] in line and "DataError" in line and path.name in line, line
