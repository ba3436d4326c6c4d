"""The ``synthetic`` dataset kind: nuScenes-format tables generated on first use.

``[dataset] kind = "synthetic"`` reads ``<root>/v1.0-*/`` with the nuScenes adapter. When
``root`` holds no table folder yet, :func:`labelfactory.data.synthetic.generate` writes one there
with the keyword arguments of ``dataset.synth`` (recorded in ``<root>/synth.json``; reusing the
folder with other arguments is an error, never a silent mix of an old dataset with a new config).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Literal

from labelfactory.data.adapters import AdapterKind, DatasetConfig
from labelfactory.data.nuscenes import NUSCENES_CATEGORIES, NuScenesAdapter
from labelfactory.errors import ConfigError, DataError


class SyntheticConfig(DatasetConfig):
    """``root``: where the generated tables are (or will be written)."""

    kind: Literal["synthetic"] = "synthetic"
    #: table folder under ``root``; when absent, ``v1.0-synthetic`` or the only ``v1.0-*`` there.
    version: str = "v1.0-mini"
    #: keyword arguments of ``labelfactory.data.synthetic.generate``.
    synth: dict = {}


def build(cfg: SyntheticConfig) -> NuScenesAdapter:
    """Generate under ``cfg.root`` when no ``v1.0-*`` table folder is there yet, then read it."""
    root = Path(cfg.root)
    if not _table_versions(root):
        _generate_synthetic(root, cfg.synth)
    _check_synth_params(root, cfg.synth)
    return NuScenesAdapter(root, _pick_version(root, cfg.version), cfg.cameras, cfg.max_frames, name="synthetic",
                           sweeps=cfg.sweeps)


ADAPTER = AdapterKind("synthetic", SyntheticConfig, build, NUSCENES_CATEGORIES)


def _table_versions(root: Path) -> list[str]:
    return sorted(p.name for p in root.glob("v1.0-*") if p.is_dir()) if root.is_dir() else []


def _pick_version(root: Path, wanted: str) -> str:
    versions = _table_versions(root)
    for choice in (wanted, "v1.0-synthetic"):
        if choice in versions:
            return choice
    if len(versions) == 1:
        return versions[0]
    raise DataError(f"cannot choose a table folder among {versions}", where=root,
                    fix="set dataset.version to one of them")


SYNTH_PARAMS_FILE = "synth.json"


def _check_synth_params(root: Path, synth: dict) -> None:
    """A generated dataset records its generator arguments; reusing it with others is an error,
    never a silent mix of an old dataset with a new config."""
    path = root / SYNTH_PARAMS_FILE
    if not synth or not path.exists():  # no arguments asked for, or a dataset made by `labelfactory synth`
        return
    recorded = json.loads(path.read_text())
    if recorded != json.loads(json.dumps(synth)):
        raise ConfigError(f"this synthetic dataset was generated with {recorded}, the config asks for {synth}",
                          where=root, fix="delete the folder to regenerate it, or point dataset.root elsewhere")


def _generate_synthetic(root: Path, synth: dict) -> None:
    """Generate into a private temp folder, then rename it into place, so concurrent callers
    never see (or write into) a half-written dataset."""
    if root.is_dir() and any(root.iterdir()):
        raise DataError("folder has files but no v1.0-* table folder", where=root,
                        fix="point dataset.root at an empty or missing folder to generate the synthetic dataset there")
    from labelfactory.data.synthetic import generate

    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        generate(tmp, **synth)
        (tmp / SYNTH_PARAMS_FILE).write_text(json.dumps(synth, sort_keys=True))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        if root.is_dir():
            root.rmdir()  # empty (checked above); fails if another process filled it meanwhile
        os.rename(tmp, root)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)  # another process finished first
        if not _table_versions(root):
            raise DataError("synthetic dataset could not be written", where=root,
                            fix="point dataset.root at an empty or missing folder") from None

