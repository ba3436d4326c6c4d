"""The example configs run from a fresh clone on the fixtures the repo ships (CI runs them here).

Each ``configs/examples/*.toml`` runs through ``fuse`` into a temporary run directory (the
relative paths of the configs resolve against the repo root, as for ``make example-*``), the
pool holds GT copies of seen classes plus pseudo labels of unseen ones, and ``labelfactory
export`` writes it in every format that applies to the dataset (files parsed back, rows counted). The COCO detections of the
KITTI example are exactly what ``tools/kitti_coco_detections.py`` makes from the fixture.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from labelfactory.cli import app
from labelfactory.config import load_config
from labelfactory.data.safe_pickle import load_data_pickle
from labelfactory.eval.export import load_submission
from labelfactory.eval.kitti_labels import parse_kitti_labels
from labelfactory.runtime.runner import Runner
from labelfactory.store.run import RunStore
from tests.conftest import REPO

EXAMPLES = REPO / "configs" / "examples"


def _tool():
    spec = importlib.util.spec_from_file_location("kitti_coco_detections", REPO / "tools" / "kitti_coco_detections.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_example_config_is_tested():
    assert sorted(p.stem for p in EXAMPLES.glob("*.toml")) == ["kitti", "nuscenes"]


def test_kitti_coco_detections_are_what_the_tool_makes(tmp_path):
    made = _tool().write(REPO / "tests" / "fixtures" / "real" / "kitti", tmp_path)
    for path in made:
        assert path.read_text() == (EXAMPLES / "kitti" / path.name).read_text(), (
            f"configs/examples/kitti/{path.name} is stale: rerun "
            "`python tools/kitti_coco_detections.py tests/fixtures/real/kitti configs/examples/kitti`")
    coco = json.loads(made[0].read_text())
    labelled = sum(1 for f in (REPO / "tests/fixtures/real/kitti/training/label_2").glob("*.txt")
                   for line in f.read_text().splitlines() if line.split() and line.split()[0] != "DontCare")
    assert len(coco["annotations"]) == labelled == 24


@pytest.fixture(scope="module")
def example_runs(tmp_path_factory):
    """name -> config of that example run through fuse (run once per module, on demand)."""
    done: dict[str, object] = {}

    def run(name: str):
        if name not in done:
            cfg = load_config(EXAMPLES / f"{name}.toml", [f'run.dir="{tmp_path_factory.mktemp(name) / "run"}"'])
            runner = Runner(cfg)
            try:
                runner.run(until="fuse")
            finally:
                runner.close()
            done[name] = cfg
        return done[name]

    return run


@pytest.fixture(autouse=True)
def _repo_cwd(monkeypatch):
    monkeypatch.chdir(REPO)  # the configs' relative paths resolve against the repo root


@pytest.mark.parametrize("name, unseen", [("kitti", {"bicycle"}), ("nuscenes", None)])
def test_example_runs_through_fuse(name, unseen, example_runs):
    cfg = example_runs(name)
    runner = Runner(cfg)
    assert all(p.fresh for ps in runner.plan(["ingest", "detect2d", "gbs", "match", "teacher", "refine", "fuse"]).values()
               for p in ps)
    store = RunStore(cfg.run.dir)
    det = store.read_table("detect2d")
    fmt = cfg.detect2d.file.format
    assert det.num_rows > 0 and set(det.column("detector").to_pylist()) == {f"file:{fmt}"}
    pool = store.read_table("fuse")
    sources = pool.column("source").to_pylist()
    classes = pool.column("class_name").to_pylist()
    split = cfg.classes.split_obj()
    assert "gt" in sources and any(s != "gt" for s in sources), f"{name}: pool has no pseudo labels: {set(sources)}"
    assert {c for c, s in zip(classes, sources) if s == "gt"} <= set(split.seen)
    pseudo = {c for c, s in zip(classes, sources) if s != "gt"}
    assert pseudo <= set(split.unseen) and pseudo
    if unseen is not None:
        assert pseudo == unseen


def test_the_tiny_example_teacher_says_it_cannot_help(example_runs):
    info = json.loads((RunStore(example_runs("kitti").run.dir).artifact_dir("teacher") / "model.json").read_text())
    assert any("trained 4 steps on 1 frames" in line for line in info["limits"]), info.get("limits")


def test_report_proposals_of_the_pool_leaves_the_seen_gt_copies_out_and_says_so(example_runs, tmp_path):
    from labelfactory.report.run import report_stage

    cfg = example_runs("kitti")
    report = json.loads(report_stage(cfg, "fuse", tmp_path)["json"].read_text())
    copies = sum(s == "gt" for s in RunStore(cfg.run.dir).read_table("fuse").column("source").to_pylist())
    assert copies == 18
    assert any(f"{copies} rows are copies of the seen-class GT" in n for n in report["notes"])
    groups = report["groups"]
    assert groups["seen"]["num_gt"] == 0 and groups["seen"]["ap"] is None, "no 'proposals 0, AP 0' seen rows"
    assert groups["all"]["classes"] == groups["unseen"]["classes"] == ["bicycle"]
    assert groups["all"]["ap"] == groups["unseen"]["ap"] > 0


def test_eval_of_the_pool_names_the_unscored_gt_copies(example_runs, tmp_path):
    from labelfactory.eval.run import eval_stage

    _, paths = eval_stage(example_runs("kitti"), "fuse", tmp_path)
    text = paths["markdown"].read_text()
    assert "Not scored: 18 rows of source gt (copies of the seen-class GT)" in text
    assert "AP_unseen scores its pseudo labels" in text


def test_the_heldout_table_measures_on_the_held_out_scenes_only(example_runs, tmp_path):
    from labelfactory.report.heldout import heldout_table

    text = heldout_table(example_runs("kitti"), tmp_path)
    head, _, *rows = text.splitlines()
    assert "1 held-out frames (000134)" in head and "unseen classes (bicycle)" in head
    assert [r.split("|")[1].strip() for r in rows[:2]] == ["GBS proposals", "fused pool"]
    assert "- student: stage predict has not run" in text
    assert (tmp_path / "heldout.md").read_text() == text


def test_the_heldout_table_refuses_a_run_without_held_out_scenes(example_runs):
    from labelfactory.errors import ConfigError
    from labelfactory.report.heldout import heldout_table

    with pytest.raises(ConfigError, match="no held-out frames"):
        heldout_table(example_runs("nuscenes"))


# ------------------------------------------------------------------------------------ export

FORMATS = ("kitti", "nuscenes-submission", "nuscenes-annotations", "mmdet3d", "openpcdet")
#: formats that do not apply to the KITTI example (nuScenes sample tokens and tables).
NUSCENES_ONLY = ("nuscenes-submission", "nuscenes-annotations")


def _kitti_rows(out: Path) -> int:
    return sum(len(parse_kitti_labels(p.read_text(), where=str(p))) for p in (out / "label_2").glob("*.txt"))


def _submission_rows(out: Path) -> int:
    (path,) = out.glob("results_*.json")
    return sum(len(boxes) for boxes in load_submission(path)["results"].values())


def _annotation_rows(out: Path) -> int:
    tables = {name: json.loads((out / f"{name}.json").read_text()) for name in ("sample_annotation", "instance", "category")}
    categories = {c["token"] for c in tables["category"]}
    assert {i["category_token"] for i in tables["instance"]} <= categories
    assert len(tables["instance"]) == len(tables["sample_annotation"])
    return len(tables["sample_annotation"])


def _info_pickle(out: Path):
    (path,) = out.glob("labelfactory_infos_*.pkl")
    return load_data_pickle(path, "export")


def _mmdet3d_rows(out: Path) -> int:
    return sum(len(d["instances"]) for d in _info_pickle(out)["data_list"])


def _openpcdet_rows(out: Path) -> int:
    return sum(len(i["annos"]["name"]) if "annos" in i else len(i["gt_names"]) for i in _info_pickle(out))


#: format -> rows its files hold, read back by parsing them.
ROWS_IN = {"kitti": _kitti_rows, "nuscenes-submission": _submission_rows, "nuscenes-annotations": _annotation_rows,
           "mmdet3d": _mmdet3d_rows, "openpcdet": _openpcdet_rows}


def _export(name: str, run_dir: str, fmt: str, out: Path):
    """``labelfactory export -c configs/examples/NAME.toml --stage fuse --format FMT --out OUT``."""
    return CliRunner().invoke(app, ["export", "-c", str(EXAMPLES / f"{name}.toml"), "-s", f'run.dir="{run_dir}"',
                                    "--stage", "fuse", "--format", fmt, "--out", str(out)])


@pytest.mark.parametrize("name", ["kitti", "nuscenes"])
@pytest.mark.parametrize("fmt", FORMATS)
def test_example_pool_exports_through_the_cli(name, fmt, example_runs, tmp_path):
    cfg = example_runs(name)
    result = _export(name, cfg.run.dir, fmt, tmp_path)
    if name == "kitti" and fmt in NUSCENES_ONLY:
        assert result.exit_code == 2, result.output
        assert f"format {fmt!r} does not apply to dataset kind 'kitti'" in result.output, result.output
        assert "openpcdet" in result.output and not any(tmp_path.iterdir())
        return
    assert result.exit_code == 0, result.output
    pool_rows = RunStore(cfg.run.dir).read_table("fuse").num_rows
    info = json.loads((tmp_path / "export.json").read_text())
    assert (info["format"], info["stage"], info["rows"]) == (fmt, "fuse", pool_rows)
    assert ROWS_IN[fmt](tmp_path) == info["rows_written"] == pool_rows - sum(info["rows_left_out"].values())
    assert f"{info['rows_written']} of {pool_rows} rows of fuse as {fmt}" in result.output
    if name == "kitti":
        assert info["rows_written"] == pool_rows, info["rows_left_out"]  # every KITTI row is in the image
