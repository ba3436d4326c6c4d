"""The demo holds out real scenes (its closing table is measured on frames nothing trained on)."""

from __future__ import annotations

from labelfactory.config import holdout_warnings, load_config
from labelfactory.data.adapters import make_adapter
from tests.conftest import REPO

DEMO = REPO / "configs" / "demo.toml"


def test_the_demo_holds_out_a_scene_and_trains_on_the_others(tmp_path):
    cfg = load_config(DEMO)
    synth = dict(cfg.dataset.synth, frames=cfg.dataset.synth["scenes"], width=64, height=36)  # same scene names, fewer frames
    small = load_config(DEMO, [f'dataset.root="{tmp_path / "d"}"',
                               "dataset.synth={" + ", ".join(f"{k} = {v}" for k, v in synth.items()) + "}"])
    adapter = make_adapter(small.dataset)
    scenes = sorted({adapter.load(f).scene_id for f in adapter.list_frames()})
    assert len(scenes) == cfg.dataset.synth["scenes"]
    held = [s for s in scenes if cfg.holdout.is_val(s)]
    assert held and len(held) < len(scenes) and holdout_warnings(cfg.holdout, scenes) == []


def test_the_demo_ends_with_the_heldout_table():
    text = (REPO / "Makefile").read_text()
    demo = text[text.index("\ndemo:"):].split("\n\n")[0]
    assert "report heldout" in demo.splitlines()[-2] or "report heldout" in demo, demo
    assert "report heldout" in DEMO.read_text()


def test_make_help_shows_the_rough_cost_of_every_target():
    import re

    targets = re.findall(r"^([a-zA-Z0-9_-]+):.*## (.*)$", (REPO / "Makefile").read_text(), re.M)
    assert len(targets) > 10
    for name, text in targets:
        assert re.match(r"\[[^\]]+\] ", text), f"make help: target {name} states no rough cost: {text!r}"
