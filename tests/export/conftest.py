"""A tiny run (synthetic nuScenes tables, through ``gbs``) and a hand-made label pool over its frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from labelfactory.boxes import Boxes, object_array
from labelfactory.schemas.codecs import GT_CODEC, LABELS_CODEC

KITTI = Path(__file__).resolve().parents[1] / "fixtures" / "real" / "kitti"


def hand_pool(frames_tbl):
    """A ``labels`` table: every GT box as a ``gt`` row (GT velocity, parent = GT id) and a shifted
    ``gbs`` copy of it (score 0.5, unknown velocity), as ``fuse`` writes them."""
    from labelfactory.data.rows import gt_table

    gt = GT_CODEC.decode(gt_table(frames_tbl))
    shifted = gt.boxes.copy()
    shifted[:, 0] += 0.7
    shifted[:, 6] += 0.2
    n = len(gt)
    rows = Boxes.cat([
        Boxes(gt.boxes, ids=object_array([f"gt:{i}" for i in gt.ids]), frame_ids=gt.frame_ids, classes=gt.classes,
              scores=np.ones(n), sources=object_array(["gt"] * n), velocity=np.nan_to_num(gt.velocity, nan=0.5),
              parents=object_array([[str(i)] for i in gt.ids])),
        Boxes(shifted, ids=object_array([f"pool:{i}" for i in gt.ids]), frame_ids=gt.frame_ids, classes=gt.classes,
              scores=np.full(n, 0.5), sources=object_array(["gbs"] * n), velocity=np.full((n, 2), np.nan),
              parents=object_array([[str(i)] for i in gt.ids])),
    ])
    return LABELS_CODEC.encode(rows)


def run_until(run_dir, until: str, *overrides: str):
    """(config, ingest table, hand-made pool) of a run in ``run_dir`` through ``until``."""
    from labelfactory.config import load_config
    from labelfactory.runtime.runner import Runner
    from labelfactory.store.run import RunStore

    cfg = load_config(None, [f'run.dir="{run_dir}"', *overrides])
    runner = Runner(cfg)
    try:
        runner.run(until=until)
    finally:
        runner.close()
    frames_tbl = RunStore(cfg.run.dir).read_table("ingest")
    return cfg, frames_tbl, hand_pool(frames_tbl)


@pytest.fixture(scope="module")
def tiny_run(tiny_dataset, tmp_path_factory):
    """(config, ingest table, hand-made pool) of a run of the tiny dataset through ``gbs``."""
    return run_until(tmp_path_factory.mktemp("export_run"), "gbs", "run.shard_size=4", 'dataset.kind="nuscenes"',
                     f'dataset.root="{tiny_dataset}"', 'dataset.version="v1.0-synthetic"')


@pytest.fixture(scope="module")
def kitti_run(tmp_path_factory):
    """The two real KITTI frames through ingest, and a hand-made pool over them."""
    return run_until(tmp_path_factory.mktemp("kitti_export_run"), "ingest", 'dataset.kind="kitti"',
                     f'dataset.root="{KITTI}"')


@pytest.fixture
def pool(tiny_run):
    """A fresh :class:`~labelfactory.export.pool.Pool` of the hand-made pool (counters at zero)."""
    from labelfactory.export.pool import pool_of_tables

    cfg, frames_tbl, table = tiny_run
    return pool_of_tables(cfg, "fuse", cfg.run.dir, frames_tbl, table)


def same_yaw(a, b, atol=1e-6):
    return np.allclose((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi, 0, atol=atol)


def all_rows(pool) -> Boxes:
    return Boxes.cat([b for _, b in pool])
