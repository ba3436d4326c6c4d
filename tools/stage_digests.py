"""Digest of every stage's output on a tiny fixed dataset: the golden of the version guard.

``Stage.version`` is the only thing between an algorithm edit and reused stale shards, so
``tests/test_stage_versions.py`` pins ``stage -> (version, digest)`` in
``tests/stage_versions.json`` and fails when a digest changes while the version stays. This
module owns the fixed run and the digest; the test and this script share it.

The fixed run: a synthetic dataset (:data:`DATASET`: 8 frames, 2 scenes, 160x90, seed 5),
shards of 4 frames, every registered stage with tiny teacher/student models trained for a few
steps and low score floors so every source of the pool has rows (:func:`fixed_config`), torch
on one thread. About half a minute on 2 cores.

The digest of a stage that writes Parquet shards (map and scene stages) is the sha256 of its
rows in shard order, canonicalised: floats
rounded to :data:`DECIMALS` decimals (float32 columns are rounded from their float64 value),
NaN as ``"nan"``, the dataset root and run directory replaced by placeholders (the ingest rows
hold sensor paths), plus the column names and types (not the field metadata). The digest of a
fit stage is that of its artifact: every tensor of every ``*.pt`` rounded the same way, JSON
files canonicalised the same way, other files by content. Rounding keeps last-bit noise of a
different machine from flipping a digest in most cases; it does not make training across CPU
kinds bit-exact, so regenerate the golden on the machine that runs the suite if the *first*
run there fails for every learning stage at once.

Regenerate the golden (after bumping the ``Stage.version`` of the stages whose output changed)::

    .venv/bin/python tools/stage_digests.py --write

Without ``--write`` it prints the digests and the stages that differ from the golden.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import math
import os
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GOLDEN = REPO / "tests" / "stage_versions.json"
REGENERATE = ".venv/bin/python tools/stage_digests.py --write"
DECIMALS = 4
DATASET = {"frames": 8, "scenes": 2, "seed": 5, "width": 160, "height": 90}


def fixed_config(dataset_root: Path, run_dir: Path):
    """The validated config of the fixed run (tiny models, a few training steps, low score floors).
    Config values are pinned here rather than taken from defaults where a default may move: a
    changed default changes the config hash, which recomputes by itself; the guard is about code."""
    from labelfactory.config import config_from_dict, config_to_dict, load_config
    from labelfactory.models import StudentConfig, TeacherConfig

    train = "{steps = 6, warmup_steps = 2, checkpoint_every = 3, log_every = 3}"
    data = config_to_dict(load_config(None, [
        f"run.dir={json.dumps(str(run_dir))}", "run.shard_size=4",
        'dataset.kind="nuscenes"', f"dataset.root={json.dumps(str(dataset_root))}", 'dataset.version="v1.0-synthetic"',
        "teacher.epochs=0", f"teacher.train={train}", "student.epochs=0", f"student.train={train}",
        "teacher_heatmaps.k=16", "holdout.val_fraction=0.5", "holdout.seed=0",
        "refine.global_top_k=8", "refine.global_min_score=0.0", "fuse.min_score=0.0", "student.pseudo_min_score=0.0",
        'fuse.sources=["gbs", "local", "global"]',  # every source: the pinned run exercises each path
    ]))
    data["teacher"]["model"] = TeacherConfig.tiny(lidar=True).model_dump(mode="json") | {"score_threshold": 0.0}
    data["student"]["model"] = StudentConfig.tiny().model_dump(mode="json")
    return config_from_dict(data)


def run_fixed(work: Path):
    """Generate the fixed dataset under ``work`` and run every registered stage; returns the config."""
    import torch

    from labelfactory.data.synthetic import generate
    from labelfactory.runtime.runner import Runner

    torch.set_num_threads(1)
    root = work / "dataset"
    generate(root, **DATASET)
    cfg = fixed_config(root, work / "run")
    runner = Runner(cfg)
    try:
        runner.run()
    finally:
        runner.close()
    return cfg


def _canonical(value, subs: list[tuple[str, str]]):
    """JSON-ready form of a row value: floats rounded, NaN named, machine paths replaced."""
    if isinstance(value, float):
        return "nan" if math.isnan(value) else round(value, DECIMALS) + 0.0
    if isinstance(value, str):
        for old, new in subs:
            value = value.replace(old, new)
        return value
    if isinstance(value, dict):
        return {k: _canonical(v, subs) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v, subs) for v in value]
    return value


def _sha(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, allow_nan=False).encode()).hexdigest()


def map_digest(stage_dir: Path, subs: list[tuple[str, str]]) -> str:
    """Digest of a map stage's shards: schema names/types and canonical rows, in shard order."""
    import pyarrow.parquet as pq

    parts = []
    for path in sorted(stage_dir.glob("part-*.parquet")):
        table = pq.read_table(path)
        schema = [[f.name, str(f.type)] for f in table.schema]
        parts.append([path.name, schema, _canonical(table.to_pylist(), subs)])
    if not parts:
        raise FileNotFoundError(f"{stage_dir}: no shards; did the fixed run finish?")
    return _sha(parts)


def fit_digest(artifact: Path, subs: list[tuple[str, str]]) -> str:
    """Digest of a fit stage's artifact: rounded tensors of ``*.pt``, canonical JSON, other bytes."""
    import torch

    def tensors(obj):
        if isinstance(obj, torch.Tensor):
            t = obj.detach().cpu()
            if t.is_floating_point():
                t = torch.round(t.double(), decimals=DECIMALS)
            return [str(obj.dtype), list(t.shape), _canonical(t.tolist(), subs)]
        if isinstance(obj, dict):
            return {str(k): tensors(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return [tensors(v) for v in obj]
        return _canonical(obj, subs)

    files = sorted(p for p in artifact.rglob("*") if p.is_file())
    if not files:
        raise FileNotFoundError(f"{artifact}: empty artifact; did the fixed run finish?")
    parts = []
    for path in files:
        rel = str(path.relative_to(artifact))
        if path.suffix == ".pt":
            content = tensors(torch.load(io.BytesIO(path.read_bytes()), map_location="cpu", weights_only=False))
        elif path.suffix == ".json":
            content = _canonical(json.loads(path.read_text()), subs)
        else:
            content = hashlib.sha256(path.read_bytes()).hexdigest()
        parts.append([rel, content])
    return _sha(parts)


def stage_digests(cfg) -> dict[str, dict[str, str]]:
    """``{stage: {"version", "digest"}}`` for every registered stage of a finished fixed run."""
    from labelfactory.stages import all_stages
    from labelfactory.store.run import RunStore

    run_dir = Path(cfg.run.dir)
    subs = [(str(Path(cfg.dataset.root).resolve()), "<dataset>"), (str(Path(cfg.dataset.root)), "<dataset>"),
            (str(run_dir.resolve()), "<run>"), (str(run_dir), "<run>")]
    out = {}
    for name, stage in all_stages().items():
        if stage.kind == "fit":
            digest = fit_digest(RunStore(run_dir).artifact_dir(name), subs)
        else:
            digest = map_digest(run_dir / name, subs)
        out[name] = {"version": stage.version, "digest": digest}
    return out


def compute() -> dict[str, dict[str, str]]:
    """Run the fixed dataset in a temporary directory and return its stage digests."""
    with tempfile.TemporaryDirectory(prefix="lf-stage-digests-") as tmp:
        return stage_digests(run_fixed(Path(tmp)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--write", action="store_true", help=f"rewrite {GOLDEN.relative_to(REPO)}")
    parser.add_argument("--golden", type=Path, default=GOLDEN, help="golden file to compare with / write")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import labelfactory

    print(f"labelfactory from {Path(labelfactory.__file__).parent}", file=sys.stderr)
    digests = compute()
    old = json.loads(args.golden.read_text()) if args.golden.exists() else {}
    for name, entry in digests.items():
        mark = "" if old.get(name) == entry else "   (differs from the golden)"
        print(f"{name:18s} v{entry['version']:6s} {entry['digest'][:16]}{mark}")
    if args.write:
        args.golden.write_text(json.dumps(digests, indent=2) + "\n")
        print(f"wrote {args.golden}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
