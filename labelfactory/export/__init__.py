"""Export a run's boxes (the label pool of ``fuse``, the student's ``predict``) for other tools.

Extension by registration: a module of this package that defines
``FORMAT = ExportFormat(name, write, description)`` is an export format; ``write(pool, out_dir)``
writes the files of that format for a :class:`~labelfactory.export.pool.Pool` under ``out_dir``
and returns their paths. Adding a format is one new module (plus its round-trip test). A format
that applies to some dataset kinds only names them (``dataset_kinds``): exporting a run of another
kind is a config error naming the formats that apply.
:func:`export_stage` is what ``labelfactory export`` runs.

Every export also writes ``export.json`` (format, stage, frames, rows written and rows left out
per reason, e.g. a box outside the KITTI camera), so no box leaves the pool unaccounted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from labelfactory.errors import ConfigError
from labelfactory.registry import collect


@dataclass(frozen=True)
class ExportFormat:
    """One export format: ``write(pool, out_dir) -> [paths written]``, a one-line ``description``,
    the ``dataset_kinds`` it applies to (empty: every kind)."""

    name: str
    write: Callable[..., list[Path]]
    description: str
    dataset_kinds: tuple[str, ...] = ()


#: dataset kinds whose frames are nuScenes samples (frame id = sample token): the nuScenes formats'.
NUSCENES_KINDS = ("nuscenes", "nuscenes-info", "synthetic")


_FORMATS: dict[str, ExportFormat] = {}


def export_formats() -> dict[str, ExportFormat]:
    """name -> :class:`ExportFormat` for every ``FORMAT`` defined in a module of this package."""
    if not _FORMATS:
        _FORMATS.update(collect("labelfactory.export", "FORMAT", ExportFormat, lambda f: f.name))
    return _FORMATS


def export_format(name: str) -> ExportFormat:
    formats = export_formats()
    if name not in formats:
        raise ConfigError(f"unknown export format {name!r}", where="--format", fix=f"use one of {', '.join(formats)}")
    return formats[name]


def check_applies(spec: ExportFormat, dataset_kind: str) -> None:
    """Refuse ``spec`` for a run of ``dataset_kind`` when the format does not apply to that kind."""
    if spec.dataset_kinds and dataset_kind not in spec.dataset_kinds:
        fits = [n for n, f in export_formats().items() if not f.dataset_kinds or dataset_kind in f.dataset_kinds]
        raise ConfigError(f"format {spec.name!r} does not apply to dataset kind {dataset_kind!r}: it is for "
                          f"{', '.join(spec.dataset_kinds)} datasets only", where="--format",
                          fix=f"export this run as one of {', '.join(fits)}")


def export_stage(config, stage: str, fmt: str, out_dir: str | Path | None = None, allow_stale: bool = False) -> list[Path]:
    """Write ``stage`` of the run of ``config`` in format ``fmt`` under ``out_dir`` (default
    ``<run>/export/<fmt>``); returns the paths written, ``export.json`` last. A stage not fresh for
    ``config`` is refused unless ``allow_stale`` (:func:`~labelfactory.export.pool.load_pool`)."""
    from labelfactory.export.pool import load_pool
    from labelfactory.report.run import check_box_stage

    spec = export_format(fmt)
    check_box_stage(stage)
    check_applies(spec, config.dataset.kind)
    pool = load_pool(config, stage, allow_stale)
    out = Path(out_dir) if out_dir is not None else pool.run_dir / "export" / fmt
    out.mkdir(parents=True, exist_ok=True)
    paths = spec.write(pool, out)
    return [*paths, pool.write_manifest(out, fmt)]
