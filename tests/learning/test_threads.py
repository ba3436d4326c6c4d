"""The learning stages give the same weights and rows whatever the host's thread count.

The teacher and the student are trained twice, in subprocesses under ``OMP_NUM_THREADS`` 1 and 2
(the count torch starts with), by the stages' own ``fit``: their ``threads`` (default 1) must make
the weights bit-identical. The inference stages (refine, teacher_heatmaps, predict) run one frame
in this process under 1 and then 2 threads and must write the same rows, and so must the pool
report's forward pass of the teacher over every class.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pyarrow.compute as pc
import pytest
import torch

from labelfactory.config import write_config
from labelfactory.data.rows import frame_from_row
from labelfactory.models import StudentConfig, TeacherConfig, build_model
from labelfactory.models.checkpoint import save_artifact
from labelfactory.runtime.runner import Runner
from labelfactory.report.pool import rectify_all_classes, val_frames
from labelfactory.runtime.stage import FrameContext
from labelfactory.stages import all_stages
from labelfactory.store.run import RunStore
from labelfactory.store.shards import read_stage
from tests.conftest import REPO
from tests.learning.conftest import link_run

LEARNED = ("teacher", "student")
INFERENCE = ("refine", "teacher_heatmaps", "predict")
#: Section keys that keep every row of an untrained model (more floats to compare).
KEEP_ALL = {"refine": {"global_min_score": 0.0}}

#: The child: print torch's starting thread count, then fit each learned stage into ``out/<stage>``.
TRAIN = """
import sys
from pathlib import Path
import torch
from labelfactory.config import load_config
from labelfactory.stages import all_stages
from labelfactory.store.run import RunStore
from tests.learning.conftest import fit_context
cfg, run_dir, out = load_config(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
print("threads", torch.get_num_threads())
for name in sys.argv[4:]:
    all_stages()[name].fit(fit_context(cfg, run_dir, name, out / name, out / f"{name}-work"))
"""


@pytest.fixture(scope="module")
def upstream(tiny_dataset, tmp_path_factory):
    """ingest ... match of the tiny dataset; returns the config of the learned stages (seen-GT student)."""
    from labelfactory.config import load_config

    from tests.learning.conftest import tiny_overrides

    run_dir = tmp_path_factory.mktemp("threads") / "run"
    cfg = load_config(None, [f'run.dir="{run_dir}"', "run.shard_size=4", 'dataset.kind="nuscenes"',
                             f'dataset.root="{tiny_dataset}"', 'dataset.version="v1.0-synthetic"', *tiny_overrides(),
                             'student.labels="seen_gt"'])
    runner = Runner(cfg)
    try:
        runner.run(only=["ingest", "detect2d", "gbs", "match"])
    finally:
        runner.close()
    return cfg


def _train(cfg, tmp_path, threads: int):
    path = tmp_path / "config.toml"
    write_config(cfg, path)
    out = tmp_path / f"omp{threads}"
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    proc = subprocess.run([sys.executable, "-c", TRAIN, str(path), cfg.run.dir, str(out), *LEARNED], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"threads {threads}" in proc.stdout  # the child really started with that many threads
    return out


def test_teacher_and_student_weights_do_not_depend_on_omp_num_threads(upstream, tmp_path):
    one, two = _train(upstream, tmp_path, 1), _train(upstream, tmp_path, 2)
    for name in LEARNED:
        a = torch.load(one / name / "model.pt", weights_only=True)["state_dict"]
        b = torch.load(two / name / "model.pt", weights_only=True)["state_dict"]
        assert sorted(a) == sorted(b)
        differ = [k for k in a if not torch.equal(a[k], b[k])]
        assert not differ, f"{name}: {len(differ)} of {len(a)} tensors differ under 1 and 2 threads, e.g. {differ[:3]}"
        info = json.loads((two / name / "model.json").read_text())
        assert info["threads"] == 1 and info["torch"] == str(torch.__version__)


def _frame_context(cfg, run_dir, name: str, artifacts: dict, **section) -> FrameContext:
    """The context of stage ``name`` for the chain frame with the most GBS proposals, set up on
    ``artifacts``, its section updated with ``section``."""
    stages = all_stages()
    gbs = read_stage(run_dir / "gbs")
    frame_id = gbs.group_by("frame_id").aggregate([("proposal_id", "count")]).sort_by(
        [("proposal_id_count", "descending")])["frame_id"][0].as_py()
    frames = read_stage(run_dir / "ingest")
    frame = frame_from_row(frames.filter(pc.equal(frames["frame_id"], frame_id)).to_pylist()[0])
    inputs = {}
    for n in stages[name].inputs:
        if stages[n].sharded:
            tbl = read_stage(run_dir / n)
            inputs[n] = tbl.filter(pc.equal(tbl["frame_id"], frame_id))
    section = getattr(cfg, name).model_copy(update=section)
    return FrameContext(frame_id, frame, section, cfg, inputs, artifacts, stages[name].setup(section, cfg, artifacts))


@pytest.fixture
def default_models(chain_run, tmp_path) -> dict[str, Path]:
    """Default-size (untrained) teacher and student artifacts, every teacher detection kept, in a run
    that shares the chain run's ingest and gbs (``<tmp>/run/<stage>/artifact``). Their convolutions
    are large enough for a second thread to change float sums (the tiny chain models' single-frame
    passes happen not to)."""
    cfg, run_dir = chain_run
    split = cfg.classes.split_obj()
    link_run(run_dir, tmp_path / "run", ["ingest", "gbs"])
    artifacts = {}
    for name, mcfg in (("teacher", TeacherConfig(score_threshold=0.0)), ("student", StudentConfig())):
        artifacts[name] = RunStore(tmp_path / "run").artifact_dir(name)
        artifacts[name].mkdir(parents=True)
        save_artifact(artifacts[name], build_model(mcfg.with_unseen(split.unseen, split.vocabulary), 0), {})
    return artifacts


def _under_1_and_2_threads(fn) -> list:
    """``fn()``'s table (as pandas) under 1 and then 2 threads, checking the count is restored after each."""
    before, out = torch.get_num_threads(), []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            out.append(fn().to_pandas())
            assert torch.get_num_threads() == threads
    finally:
        torch.set_num_threads(before)
    return out


def test_inference_stages_write_the_same_rows_whatever_the_thread_count(chain_run, default_models):
    cfg, run_dir = chain_run
    differ = []
    for name in INFERENCE:
        ctx = _frame_context(cfg, run_dir, name, default_models, **KEEP_ALL.get(name, {}))
        one, two = _under_1_and_2_threads(lambda: all_stages()[name].run_frame(ctx))
        assert len(one), f"{name}: no rows to compare"
        if not one.equals(two):  # NaN == NaN here
            differ.append(name)
    assert not differ, f"rows differ under 1 and 2 threads: {differ}"


def test_report_pool_rectifies_every_class_under_refines_thread_count(chain_run, default_models, tmp_path):
    cfg, run_dir = chain_run
    frames_tbl, gbs = read_stage(run_dir / "ingest"), read_stage(run_dir / "gbs")
    frames = val_frames(frames_tbl, cfg.holdout)
    one, two = _under_1_and_2_threads(lambda: rectify_all_classes(tmp_path / "run", frames_tbl, gbs, frames))
    assert len(one) and one.equals(two)
