"""Saving and loading models and training checkpoints, atomically.

A *model file* holds ``{"format", "kind", "config", "state_dict"}`` and rebuilds the model without the
code that trained it (:func:`load_model`). A *training checkpoint* (``ckpt-<step>.pt`` in a work
directory) also holds the optimizer state, the torch RNG state, the completed step count and the
intra-op thread count and torch version it was trained under (:mod:`labelfactory.models.threads`),
so that resuming continues exactly where the run stopped. A fit stage's *artifact* is a folder with
the model file ``model.pt`` and ``model.json`` (what the stage reports about the training, with the
thread count and torch version it ran under) (:func:`save_artifact` / :func:`load_artifact`). A
model of a vocabulary other than nuScenes' (the default) records it in both files under
``vocabulary`` (its table); loading rebuilds the model over it and checks it against the run's. Every file is written to a temp name and renamed
into place (:func:`labelfactory.store.atomic.atomic_path`); unreadable checkpoints are skipped when
resuming, falling back to the previous good one. A file that cannot be written for lack of space (an
``OSError`` ENOSPC/EDQUOT, or torch's writer ``RuntimeError`` such as ``unexpected pos`` with too little
free space) is a :class:`StageError` naming it, the free space and the step a rerun resumes from; its
temp file is removed.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

import torch

from labelfactory.classes import DEFAULT_VOCABULARY, NUSCENES, Vocabulary
from labelfactory.config import canonical_hash
from labelfactory.errors import StageError
from labelfactory.models.config import StudentConfig, TeacherConfig
from labelfactory.models.student import CenterPointStudent
from labelfactory.models.teacher import BEVTeacher
from labelfactory.models.threads import provenance
from labelfactory.store.atomic import atomic_path, free_bytes, out_of_space

log = logging.getLogger(__name__)

MODEL_FORMAT = "labelfactory-model-v1"
CHECKPOINT_FORMAT = "labelfactory-train-v1"
_CKPT_RE = re.compile(r"^ckpt-(\d{8})\.pt$")
MODEL_FILE = "model.pt"
INFO_FILE = "model.json"

Model = BEVTeacher | CenterPointStudent
_KINDS: dict[str, tuple[type, type]] = {
    "teacher": (BEVTeacher, TeacherConfig),
    "student": (CenterPointStudent, StudentConfig),
}


def build_model(cfg: TeacherConfig | StudentConfig, seed: int = 0) -> Model:
    """A freshly initialised teacher or student; weights depend only on ``cfg`` and ``seed``."""
    torch.manual_seed(seed)
    if isinstance(cfg, TeacherConfig):
        return BEVTeacher(cfg)
    if isinstance(cfg, StudentConfig):
        return CenterPointStudent(cfg)
    raise TypeError(f"expected TeacherConfig or StudentConfig, got {type(cfg).__name__}")


#: How torch's zip writer reports a failed write (it never says why: usually a full disk).
_TORCH_WRITE_FAILED = ("unexpected pos", "file write failed", "PytorchStreamWriter failed")


def _tensor_bytes(obj: Any) -> int:
    """Bytes of the tensors in a (nested) dict: about the size of its torch file."""
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(_tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_tensor_bytes(v) for v in obj)
    return 0


def _write_error(exc: BaseException, path: Path, needed: int) -> StageError | None:
    """The clear error for a torch file that could not be written, or None when ``exc`` is not a
    failed write (then it is raised as it is)."""
    torch_write = isinstance(exc, RuntimeError) and any(m in str(exc) for m in _TORCH_WRITE_FAILED)
    if not (out_of_space(exc) or torch_write):
        return None
    free = free_bytes(path.parent)
    if _CKPT_RE.match(path.name):
        done = list_checkpoints(path.parent)
        resume = f"resume from step {done[0][0]}" if done else "start training again (no checkpoint was written yet)"
    else:
        resume = "resume training from its last checkpoint"
    mb = f"{free / 2**20:.0f} MB free"
    if out_of_space(exc) or free < needed:
        return StageError(f"no space left on the device writing {path} ({mb}, the file needs about "
                          f"{needed / 2**20:.0f} MB)", where=path.parent,
                          fix=f"free space and rerun the same command to {resume}")
    return StageError(f"writing {path} failed (torch: {str(exc).strip()[:200]}; {mb})", where=path.parent,
                      fix=f"check the device (a quota, a removed folder) and rerun the same command to {resume}")


def save_torch(obj: dict[str, Any], path: str | Path) -> Path:
    """``torch.save`` to a temp file next to ``path``, then rename (never a half-written file, no temp
    file left behind). A write that fails for lack of space is a :class:`StageError` (module docstring)."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            torch.save(obj, tmp)
    except (OSError, RuntimeError) as exc:
        error = _write_error(exc, path, _tensor_bytes(obj))
        if error is None:
            raise
        raise error from None
    return path


def _vocabulary_record(model: Model) -> dict[str, Any]:
    """``{"vocabulary": table}`` for a model of a non-default vocabulary, else nothing."""
    vocabulary = model.cfg.vocabulary
    return {} if vocabulary.name == DEFAULT_VOCABULARY else {"vocabulary": vocabulary.to_table()}


def save_model(model: Model, path: str | Path) -> Path:
    """Write ``model`` (kind, config, vocabulary unless the default, and weights, as host tensors
    whatever the model's device) to ``path`` atomically."""
    config = model.cfg.model_dump(mode="json")
    state = {k: v.cpu() for k, v in model.state_dict().items()}
    return save_torch({"format": MODEL_FORMAT, "kind": model.kind, "config": config, **_vocabulary_record(model),
                       "state_dict": state}, path)


def _read(path: Path) -> dict[str, Any]:
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise StageError("model file not found", where=path, fix="run the training stage that writes it") from None
    except Exception as exc:  # torch raises many types for truncated/corrupt files
        raise StageError(f"model file is corrupt or not a torch file ({type(exc).__name__}: {exc})", where=path,
                         fix="delete it and rerun the training stage") from None
    if not isinstance(obj, dict):
        raise StageError("model file does not hold a labelfactory model", where=path, fix="rerun the training stage")
    return obj


def load_model(path: str | Path) -> Model:
    """Rebuild a teacher or student from a file written by :func:`save_model` (eval mode)."""
    path = Path(path)
    obj = _read(path)
    if obj.get("format") != MODEL_FORMAT or obj.get("kind") not in _KINDS:
        raise StageError(f"not a labelfactory model file (format {obj.get('format')!r}, kind {obj.get('kind')!r})", where=path,
                         fix="point to the artifact written by the teacher/student stage")
    cls, cfg_cls = _KINDS[obj["kind"]]
    vocabulary = Vocabulary.from_table(obj["vocabulary"]) if "vocabulary" in obj else NUSCENES
    model = cls(cfg_cls.for_vocabulary(vocabulary, obj["config"]))
    try:
        model.load_state_dict(obj["state_dict"])
    except RuntimeError as exc:
        raise StageError(f"model weights do not fit its config: {exc}", where=path, fix="rerun the training stage") from None
    return model.eval()


def save_artifact(out_dir: str | Path, model: Model, info: dict) -> Path:
    """Write ``model.pt`` and ``model.json`` (``info`` + the model's kind and config hash, the thread
    count in force and the torch version)."""
    out_dir = Path(out_dir)
    path = save_model(model, out_dir / MODEL_FILE)
    config = model.cfg.model_dump(mode="json")
    meta = {"kind": model.kind, "model_config_hash": canonical_hash(config), **_vocabulary_record(model), **provenance(),
            **info}
    (out_dir / INFO_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True, default=float) + "\n")
    return path


def load_artifact(artifacts: dict[str, Path], stage: str, kind: str, vocabulary: Vocabulary | None = None) -> Model:
    """The model of upstream fit stage ``stage`` (its ``model.pt``), checked to be a ``kind`` (and,
    when given, to predict the classes of ``vocabulary``, the run's)."""
    if stage not in artifacts:
        raise StageError(f"no artifact of stage {stage!r} among the inputs", where=stage,
                         fix=f"declare {stage!r} in the stage's inputs")
    path = Path(artifacts[stage]) / MODEL_FILE
    model = load_model(path)
    if model.kind != kind:
        raise StageError(f"expected a {kind} model, found a {model.kind}", where=path, fix=f"rerun the {stage} stage")
    if vocabulary is not None and model.cfg.vocabulary != vocabulary:
        raise StageError(f"the {kind} was trained over vocabulary {model.cfg.vocabulary!r}, the run uses {vocabulary!r}",
                         where=path, fix=f"rerun the {stage} stage with this classes.vocabulary")
    return model


def checkpoint_path(work_dir: str | Path, step: int) -> Path:
    return Path(work_dir) / f"ckpt-{step:08d}.pt"


def list_checkpoints(work_dir: str | Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of the training checkpoints in ``work_dir``, newest first."""
    d = Path(work_dir)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _CKPT_RE.match(p.name))]
    return sorted(found, reverse=True)


def save_checkpoint(work_dir: str | Path, step: int, model: Model, optimizer: torch.optim.Optimizer, keep: int = 2) -> Path:
    """Write the training state after ``step`` completed steps (with :func:`provenance`); keep the newest
    ``keep`` checkpoints."""
    path = save_torch(
        {
            "format": CHECKPOINT_FORMAT,
            "step": int(step),
            "kind": model.kind,
            "config": model.cfg.model_dump(mode="json"),
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(),
            **provenance(),
        },
        checkpoint_path(work_dir, step),
    )
    for _, old in list_checkpoints(work_dir)[max(keep, 1) :]:
        old.unlink(missing_ok=True)
    return path


def load_latest_checkpoint(work_dir: str | Path, model: Model) -> dict[str, Any] | None:
    """The newest readable checkpoint of ``work_dir`` that belongs to ``model``'s kind and config.

    Corrupt, truncated or foreign checkpoints are skipped with a warning (the previous good one is
    used). Returns the checkpoint dict, or None when there is none to resume from.
    """
    want = model.cfg.model_dump(mode="json")
    for step, path in list_checkpoints(work_dir):
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            log.warning("skipping unreadable checkpoint %s (%s: %s)", path, type(exc).__name__, exc)
            continue
        if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT or obj.get("step") != step:
            log.warning("skipping %s: not a labelfactory training checkpoint", path)
            continue
        if obj.get("kind") != model.kind or obj.get("config") != want:
            log.warning("skipping %s: it belongs to another model configuration", path)
            continue
        return obj
    return None
