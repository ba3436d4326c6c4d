"""Plumbing shared by the learning stages (teacher, refine, teacher_heatmaps, student, predict).

* :class:`BoxSet` — the boxes of one frame read from a ``proposals`` or ``labels`` table
  (``(N, 7)`` float64 in the box convention of :mod:`labelfactory.geometry.boxes`, classes,
  scores in [0, 1], row ids).
* Label targets: :func:`seen_gt` (the only GT a learning stage may read: seen classes, with
  LiDAR support) and :func:`pseudo_labels` (unseen-class boxes of a proposal source).
* :class:`FrameBatches` — ``step -> Batch`` over training frames, built on the fly (images and
  points are decoded per step, never all held in memory), in a seeded order per epoch so that
  a resumed training sees exactly the batches an uninterrupted one would.
* Model artifacts: :func:`save_artifact` / :func:`load_artifact` (``model.pt`` + ``model.json``)
  and :class:`HistoryLog`, a per-step loss log in the fit work directory that survives crashes.
* Output rows: :func:`labels_table` (``schemas.LABELS``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Generic, Iterable, Sequence, TypeVar

import numpy as np
import pyarrow as pa
import torch

from labelfactory.classes import Split
from labelfactory.config import HoldoutSection, canonical_hash
from labelfactory.data.frame import Frame, GTBoxes
from labelfactory.errors import StageError
from labelfactory.geometry.boxes import BOX_COLUMNS
from labelfactory.geometry.iou import bev_iou
from labelfactory.models import Batch, FrameSample, TrainConfig, collate, load_model, save_model
from labelfactory.models.checkpoint import Model
from labelfactory.schemas import LABELS

MODEL_FILE = "model.pt"
INFO_FILE = "model.json"
HISTORY_FILE = "history.jsonl"

T = TypeVar("T")


# --------------------------------------------------------------------------- boxes of a frame


@dataclass(frozen=True)
class BoxSet:
    """Boxes of one frame: ``boxes`` (N, 7) float64, ``classes`` (N,) object, ``scores`` (N,)
    float64, ``ids`` (N,) object (``proposal_id`` or ``label_id``), ``sources`` (N,) object."""

    boxes: np.ndarray
    classes: np.ndarray
    scores: np.ndarray
    ids: np.ndarray
    sources: np.ndarray

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @classmethod
    def empty(cls) -> "BoxSet":
        return cls(np.zeros((0, 7)), np.zeros(0, object), np.zeros(0), np.zeros(0, object), np.zeros(0, object))

    @classmethod
    def from_table(cls, tbl: pa.Table, source: str = "") -> "BoxSet":
        """From a ``proposals`` table (id = ``proposal_id``, source = ``source``) or a ``labels``
        table (id = ``label_id``, source = its ``source`` column)."""
        if tbl.num_rows == 0:
            return cls.empty()
        boxes = np.stack([tbl.column(c).to_numpy(zero_copy_only=False) for c in BOX_COLUMNS], axis=1).astype(np.float64)
        id_col = "proposal_id" if "proposal_id" in tbl.column_names else "label_id"
        sources = (np.asarray(tbl.column("source").to_pylist(), object) if "source" in tbl.column_names
                   else np.full(tbl.num_rows, source, object))
        return cls(boxes, np.asarray(tbl.column("class_name").to_pylist(), object),
                   tbl.column("score").to_numpy(zero_copy_only=False).astype(np.float64),
                   np.asarray(tbl.column(id_col).to_pylist(), object), sources)

    def select(self, mask: np.ndarray) -> "BoxSet":
        return BoxSet(self.boxes[mask], self.classes[mask], self.scores[mask], self.ids[mask], self.sources[mask])


def seen_gt(frame: Frame, split: Split, min_points: int = 1) -> GTBoxes:
    """The frame's seen-class GT with at least ``min_points`` LiDAR points: all the GT that a
    learning stage may read (unseen-class GT is dropped before anything looks at it)."""
    gt = frame.gt
    keep = np.array([split.is_seen(c) for c in gt.classes], dtype=bool) & (gt.num_points >= min_points)
    return gt.select(keep)


def pseudo_labels(candidates: BoxSet, split: Split, min_score: float, seen_boxes: np.ndarray,
                  max_seen_overlap: float = 0.1) -> BoxSet:
    """Unseen-class ``candidates`` scoring at least ``min_score`` whose BEV IoU with every seen GT
    box (``seen_boxes`` (G, 7)) is at most ``max_seen_overlap`` (those regions are labelled)."""
    unseen = set(split.unseen)
    keep = np.array([c in unseen for c in candidates.classes], dtype=bool) & (candidates.scores >= min_score)
    out = candidates.select(keep)
    if len(out) and len(seen_boxes):
        out = out.select(bev_iou(out.boxes, seen_boxes).max(axis=1) <= max_seen_overlap)
    return out


# --------------------------------------------------------------------------- frames and batches


def is_train_frame(frame: Frame, holdout: HoldoutSection) -> bool:
    """Training frames are those of scenes the holdout does not reserve for validation."""
    return not holdout.is_val(frame.scene_id)


def tables_by_frame(rows: Iterable[tuple[Frame, pa.Table]], frame_ids: set[str]) -> dict[str, pa.Table]:
    """``frame_id -> table`` for the frames in ``frame_ids`` of a ``FitContext.read`` stream."""
    return {frame.frame_id: tbl for frame, tbl in rows if frame.frame_id in frame_ids}


class FrameBatches(Generic[T]):
    """``step -> Batch``: ``frames_per_batch`` items per step, built by ``build(item)`` on demand.

    Every epoch visits ``len(items) // frames_per_batch`` batches (at least one) in a permutation
    seeded by ``(seed, epoch)``, so the batch of a step depends on the step alone.
    """

    def __init__(self, items: Sequence[T], build: Callable[[T], FrameSample], frames_per_batch: int, seed: int):
        if not items:
            raise ValueError("FrameBatches needs at least one item")
        self.items = list(items)
        self.build = build
        self.per_batch = max(1, min(int(frames_per_batch), len(self.items)))
        self.seed = int(seed)
        self.batches_per_epoch = len(self.items) // self.per_batch

    def indices(self, step: int) -> list[int]:
        """Item indices of the batch of ``step``."""
        epoch, pos = divmod(int(step), self.batches_per_epoch)
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        perm = torch.randperm(len(self.items), generator=gen).tolist()
        return perm[pos * self.per_batch : (pos + 1) * self.per_batch]

    def __call__(self, step: int) -> Batch:
        return collate([self.build(self.items[i]) for i in self.indices(step)])


def training_schedule(train: TrainConfig, epochs: float, batches_per_epoch: int) -> TrainConfig:
    """The loop config of a fit stage: ``ceil(epochs x batches_per_epoch)`` steps, at most
    ``train.steps`` (``epochs = 0``: exactly ``train.steps``); the warm-up is capped at a fifth of
    the steps so that short trainings on small datasets still reach the full learning rate."""
    steps = train.steps if epochs <= 0 else max(1, min(train.steps, int(np.ceil(epochs * batches_per_epoch))))
    return train.model_copy(update={"steps": steps, "warmup_steps": min(train.warmup_steps, max(1, steps // 5))})


# --------------------------------------------------------------------------- artifacts


class HistoryLog:
    """Per-step training losses appended to ``<work_dir>/history.jsonl``.

    A crashed run may have logged steps past its last checkpoint; the resumed run logs them again
    and :meth:`read` keeps the last record of each step, so the history equals that of an
    uninterrupted run.
    """

    def __init__(self, work_dir: Path):
        self.path = Path(work_dir) / HISTORY_FILE

    def __call__(self, step: int, parts: dict[str, float]) -> None:
        with open(self.path, "a") as fh:
            fh.write(json.dumps({"step": int(step), **{k: float(v) for k, v in parts.items()}}) + "\n")

    def read(self) -> list[dict[str, float]]:
        if not self.path.exists():
            return []
        by_step: dict[int, dict] = {}
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # a line cut short by a crash
                continue
            by_step[int(rec["step"])] = rec
        return [by_step[s] for s in sorted(by_step)]


def history_summary(history: list[dict[str, float]], every: int = 10) -> dict:
    """Compact loss curve: the mean of each block of ``every`` steps, per loss part."""
    blocks = []
    for start in range(0, len(history), max(every, 1)):
        block = history[start : start + every]
        keys = sorted({k for h in block for k in h if k != "step"})
        blocks.append({"step": int(block[-1]["step"]) + 1,
                       **{k: round(float(np.mean([h[k] for h in block if k in h])), 5) for k in keys}})
    return {"steps": len(history), "every": every, "blocks": blocks}


def save_artifact(out_dir: Path, model: Model, info: dict) -> Path:
    """Write ``model.pt`` and ``model.json`` (``info`` + the model's kind and config hash)."""
    out_dir = Path(out_dir)
    path = save_model(model, out_dir / MODEL_FILE)
    config = model.cfg.model_dump(mode="json")
    meta = {"kind": model.kind, "model_config_hash": canonical_hash(config), **info}
    (out_dir / INFO_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True, default=float) + "\n")
    return path


def load_artifact(artifacts: dict[str, Path], stage: str, kind: str) -> Model:
    """The model of upstream fit stage ``stage`` (its ``model.pt``), checked to be a ``kind``."""
    if stage not in artifacts:
        raise StageError(f"no artifact of stage {stage!r} among the inputs", where=stage,
                         fix=f"declare {stage!r} in the stage's inputs")
    path = Path(artifacts[stage]) / MODEL_FILE
    model = load_model(path)
    if model.kind != kind:
        raise StageError(f"expected a {kind} model, found a {model.kind}", where=path, fix=f"rerun the {stage} stage")
    return model


# --------------------------------------------------------------------------- output rows


def labels_table(frame_id: str, boxes: np.ndarray, classes: Sequence[str], scores: np.ndarray, source: str,
                 ids: Sequence[str], parents: Sequence[Sequence[str]], velocity: np.ndarray | None = None) -> pa.Table:
    """Rows of ``schemas.LABELS``: ``boxes`` (N, 7), ``scores`` (N,) in [0, 1], ``velocity``
    (N, 2) m/s or None (NaN)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n = boxes.shape[0]
    vel = np.full((n, 2), np.nan) if velocity is None else np.asarray(velocity, dtype=np.float64).reshape(n, 2)
    columns = {
        "label_id": list(ids),
        "frame_id": [frame_id] * n,
        "class_name": [str(c) for c in classes],
        **{c: boxes[:, j].astype(np.float32) for j, c in enumerate(BOX_COLUMNS)},
        "score": np.clip(np.asarray(scores, dtype=np.float64), 0.0, 1.0).astype(np.float32),
        "source": [source] * n,
        "vx": vel[:, 0].astype(np.float32),
        "vy": vel[:, 1].astype(np.float32),
        "parents": [list(p) for p in parents],
    }
    return pa.table(columns, schema=LABELS)

