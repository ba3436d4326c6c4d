"""Typed run configuration: one TOML file, a section per stage, ``--set`` overrides, canonical hashes.

Layout of a config file::

    [run]        name, dir, shard_size, workers, scheduler, retries, on_error
    [dataset]    kind, root, ... (the kind's keys)  (labelfactory.data.adapters.DatasetConfig)
    [classes]    vocabulary = "nuscenes" | "kitti" | a table; split = "novel4" | "novel7" | seen/unseen
    [holdout]    val_fraction, seed, val_scenes: train/validation split by scene
    [<stage>]    one section per registered stage    (the stage's ``config_type``)

Every section is a pydantic model with ``extra="forbid"``, so unknown or mistyped keys fail with a
message naming ``section.key``. A stage's cache key hashes its own section plus the global sections
it ``uses`` (canonical JSON, sorted keys), so changing a field invalidates exactly that stage and,
through fingerprints, everything downstream.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from pathlib import Path
from typing import Any, Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, SerializeAsAny, ValidationError, create_model, model_validator

from labelfactory.classes import DEFAULT_VOCABULARY, Split, Vocabulary, get_vocabulary
from labelfactory.errors import ConfigError


class Section(BaseModel):
    """Base of every config section: unknown keys are errors. A sub-model field's default is its
    class's defaults, so a partial table (``[teacher.model]`` with one key, or ``--set
    teacher.model.lidar=false``) overrides only those keys of it."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class RunSection(Section):
    """Where and how a run executes. Not part of any cache key except through shard layout."""

    #: the run's name (shown by status and reports; names the default run directory).
    name: str = "default"
    #: run directory; default ``runs/<name>``.
    dir: str | None = None
    #: frames per shard of the frame-sharded stages.
    shard_size: int = 8
    #: local dask workers (1 = serial, in this process).
    workers: int = 1
    #: address of an existing dask scheduler, tcp://HOST:PORT (empty = local).
    scheduler: str = ""
    #: attempts per shard task on a cluster before it counts as failed.
    retries: int = 1
    #: "fail": stop at the first failing frame; "skip": record it in _failures.parquet and go on.
    on_error: Literal["fail", "skip"] = "fail"
    #: how a frame's sensor files join its fingerprint: "stat" (path, size, mtime: fast) or
    #: "content" (also the sha256 of their bytes, read once per process; catches a same-size edit
    #: with the mtime restored). See :mod:`labelfactory.data.checks`. Left out of the dumped
    #: config at its default.
    fingerprint: Literal["stat", "content"] = Field("stat", exclude_if=lambda v: v == "stat")

    @model_validator(mode="after")
    def _default_dir(self):
        if self.dir is None:
            self.dir = f"runs/{self.name}"
        return self


class VocabularyTable(Section):
    """A user's own vocabulary (``[classes.vocabulary]``): ``classes`` in order, ``size_priors``
    class -> [l, w, h] metres for every class, ``half_turn`` / ``headingless`` classes (heading
    only up to a half turn / none; every other class has a full heading)."""

    #: the vocabulary's name, shown in messages (a registered one, "nuscenes" or "kitti", may not be taken).
    name: str = "custom"
    #: the detection classes, in order (the models' class channels).
    classes: list[str]
    #: class -> [l, w, h] metres, for every class (GBS size priors).
    size_priors: dict[str, tuple[float, float, float]]
    #: classes whose heading is defined only up to a half turn (no front/back).
    half_turn: list[str] = []
    #: classes without a heading (e.g. cones); every other class has a full heading.
    headingless: list[str] = []


class ClassesSection(Section):
    """The class vocabulary and its seen/unseen split: a named one of the vocabulary (nuscenes:
    ``novel4``, ``novel7``) or explicit lists."""

    #: "nuscenes" (the default), "kitti", or a table of one's own (classes, size_priors, half_turn, headingless).
    vocabulary: str | VocabularyTable = DEFAULT_VOCABULARY
    #: a named split of the vocabulary: nuscenes "novel4" (unseen truck, bus, motorcycle, traffic_cone) or "novel7"; kitti has none.
    split: str = "novel4"
    #: seen classes (override split; alone: every other class is unseen).
    seen: list[str] | None = None
    #: unseen classes (override split; alone: every other class is seen).
    unseen: list[str] | None = None

    def vocabulary_obj(self) -> Vocabulary:
        spec = self.vocabulary
        return get_vocabulary(spec if isinstance(spec, str) else spec.model_dump())

    def split_obj(self) -> Split:
        return self.vocabulary_obj().split(self.split, self.seen, self.unseen)

    def hash_view(self) -> dict:
        """The section as cache keys hash it (the default vocabulary leaves the key as it was)."""
        data = self.model_dump(mode="json")
        if data["vocabulary"] == DEFAULT_VOCABULARY:
            del data["vocabulary"]
        return data


class HoldoutSection(Section):
    """Train/validation split by scene: a scene is held out when it is listed in ``val_scenes``
    or a stable hash of its id (and ``seed``) falls below ``val_fraction``. Learning stages train
    on the rest; pool reports, the ablation and the demo's closing table measure on held-out
    scenes only (:func:`holdout_warnings` names a split with nothing on one side)."""

    #: fraction of scenes held out by a stable hash of the scene id (0 = none by hash).
    val_fraction: float = Field(default=0.25, ge=0.0, lt=1.0)
    #: salt of that hash.
    seed: int = 0
    #: scene ids held out in any case (KITTI: frame ids; nuScenes: scene names such as "scene-0061").
    val_scenes: list[str] = []

    def is_val(self, scene_id: str) -> bool:
        if scene_id in self.val_scenes:
            return True
        digest = hashlib.sha256(f"{self.seed}:{scene_id}".encode()).digest()
        return int.from_bytes(digest[:8], "big") / 2**64 < self.val_fraction

    def frames(self, frame_ids: list[str], scene_ids: list[str], side: Literal["heldout", "train"]) -> list[str]:
        """The ids of ``frame_ids`` (in order; ``scene_ids`` their scenes) on one ``side`` of the
        split: the held-out scenes' frames or the training scenes'. An empty side is a
        :class:`~labelfactory.errors.ConfigError` naming the fix."""
        held = side == "heldout"
        chosen = [f for f, s in zip(frame_ids, scene_ids) if self.is_val(s) == held]
        if not chosen:
            raise ConfigError(
                "no held-out frames: every measurement would be on training frames" if held
                else "no training frames: every scene is held out", where="holdout",
                fix="list scenes in holdout.val_scenes, raise holdout.val_fraction or use more scenes" if held
                else "lower holdout.val_fraction or remove scenes from holdout.val_scenes")
        return chosen

    def hash_view(self) -> dict:
        """The section as cache keys hash it (an empty ``val_scenes`` leaves the key as it was)."""
        data = self.model_dump(mode="json")
        if not data["val_scenes"]:
            del data["val_scenes"]
        return data


def holdout_warnings(holdout: HoldoutSection, scenes: list[str]) -> list[str]:
    """One line per empty side of the split of ``scenes``: no scene held out (every measurement
    is then on training frames) or no scene left to train on."""
    val = [s for s in scenes if holdout.is_val(s)]
    missing = sorted(set(holdout.val_scenes) - set(scenes))
    out = []
    if missing:
        out.append(f"holdout.val_scenes names {len(missing)} scene(s) the dataset does not have: "
                   f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
    if scenes and not val:
        out.append(f"0 of {len(scenes)} scenes are held out: reports and eval measure on training frames "
                   "(set holdout.val_scenes or raise holdout.val_fraction)")
    elif scenes and len(val) == len(scenes):
        out.append(f"all {len(scenes)} scenes are held out: 0 remain for training the teacher and student "
                   "(shorten holdout.val_scenes or lower holdout.val_fraction)")
    return out


GLOBAL_SECTIONS = ("run", "dataset", "classes", "holdout")


def _config_model() -> type[BaseModel]:
    from labelfactory.data.adapters import DatasetConfig
    from labelfactory.stages import all_stages

    fields: dict[str, Any] = {
        "run": (RunSection, RunSection()),
        "dataset": (SerializeAsAny[DatasetConfig], DatasetConfig()),
        "classes": (ClassesSection, ClassesSection()),
        "holdout": (HoldoutSection, HoldoutSection()),
    }
    for name, stage in all_stages().items():
        fields[name] = (SerializeAsAny[stage.config_type], stage.config_type())  # a union section dumps its own keys
    return create_model("RunConfig", __config__=ConfigDict(extra="forbid"), **fields)


_MODELS: dict[tuple[str, ...], type[BaseModel]] = {}


def config_model() -> type[BaseModel]:
    """The run config model of the registered stages (one section each; plugins included)."""
    from labelfactory.stages import all_stages

    key = tuple(all_stages())
    if key not in _MODELS:
        _MODELS[key] = _config_model()
    return _MODELS[key]


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``section.key=value`` overrides (value parsed as TOML, else a string)."""
    out = json.loads(json.dumps(data))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form section.key=value", where="--set",
                              fix="write e.g. --set gbs.preset=fnp")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) < 2:
            raise ConfigError(f"override key {key!r} needs a section", where="--set", fix="write section.key=value")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{key}: {p} is not a section", where="--set")
        node[parts[-1]] = _parse_value(value.strip())
    return out


def _format_validation(exc: ValidationError, source: str) -> ConfigError:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        if err["type"] == "extra_forbidden":
            lines.append(f"{loc}: unknown key")
        else:
            lines.append(f"{loc}: {err['msg']} (got {err.get('input')!r})")
    return ConfigError("invalid configuration:\n    " + "\n    ".join(lines), where=source,
                       fix="fix or remove the keys above; `labelfactory config` prints every valid key with its default")


def _refuse_undecodable(data: Any, key: str = "") -> None:
    """A :class:`ConfigError` naming the first key whose text holds bytes that are not UTF-8 (a
    surrogate-escaped path from the command line, e.g. ``run.dir`` of ``os.fsdecode(b"runs/\\xff")``)."""
    if isinstance(data, dict):
        for k, v in data.items():
            _refuse_undecodable(v, f"{key}.{k}" if key else str(k))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            _refuse_undecodable(v, f"{key}[{i}]")
    elif isinstance(data, str):
        try:
            data.encode("utf-8")
        except UnicodeEncodeError:
            raw = data.encode("utf-8", "surrogateescape")
            raise ConfigError(f"the value holds bytes that are not UTF-8 ({raw!r})", where=key,
                              fix=f"rename it to a UTF-8 name (or make a link with a UTF-8 name to it) and set {key} "
                                  "to that") from None


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> BaseModel:
    """Read a TOML config (or the defaults when ``path`` is None), apply overrides, validate (text
    that is not UTF-8 is refused naming its key)."""
    data: dict = {}
    source = "<defaults>"
    if path is not None:
        path = Path(path)
        source = str(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError("config file not found", where=path, fix="pass an existing --config file") from None
        except IsADirectoryError:
            raise ConfigError("the config path is a directory", where=path, fix="pass a TOML file to --config") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"config file is not UTF-8 text (byte {exc.start}: {exc.object[exc.start:exc.start + 1]!r})",
                              where=path, fix="save the file as UTF-8 (TOML files are UTF-8)") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"not valid TOML: {exc}", where=path) from None
    data = apply_overrides(data, overrides or [])
    _refuse_undecodable(data)
    try:
        cfg = config_model().model_validate(data)
    except ValidationError as exc:
        raise _format_validation(exc, source) from None
    cfg.classes.split_obj()  # validates class names early
    return cfg


def config_to_dict(cfg: BaseModel) -> dict:
    return cfg.model_dump(mode="json")


def config_from_dict(data: dict) -> BaseModel:
    return config_model().model_validate(data)


def strip_none(obj: Any) -> Any:
    """``obj`` without None values in its dicts (recursively; TOML has no null)."""
    if isinstance(obj, dict):
        return {k: strip_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [strip_none(v) for v in obj]
    return obj


def config_toml(cfg: BaseModel) -> str:
    """The effective config as TOML text (None values omitted)."""
    return tomli_w.dumps(strip_none(config_to_dict(cfg)))


def write_config(cfg: BaseModel, path: str | Path) -> None:
    """Write the effective config as TOML, atomically (temp name, fsync, rename)."""
    from labelfactory.store.atomic import write_bytes_atomic

    write_bytes_atomic(path, config_toml(cfg).encode())


def canonical_hash(obj: Any) -> str:
    """sha256 of canonical JSON (sorted keys, no whitespace)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def stage_config_hash(cfg: BaseModel, stage_name: str, uses: tuple[str, ...]) -> str:
    """Cache-key hash of one stage: its own section plus the global sections it uses."""
    data = config_to_dict(cfg)
    views = {u: getattr(getattr(cfg, u), "hash_view", lambda u=u: data[u])() for u in (stage_name, *uses)}
    return canonical_hash({"stage": views.pop(stage_name), "uses": views})
