"""LiDAR point-file formats: one :class:`LidarFormat` record per format, looked up by name.

A record owns everything the pipeline needs to know about a format: how many values a point
has, how its intensity maps to ``[0, 1]`` (``intensity_scale``, used by the models' point
encoders), the farthest plausible return (``max_range``) and the reader that turns a file into a
``(P, dims)`` float32 array. A new format (e.g. a Feather sweep) is one more
:func:`register_lidar_format` call with its own reader. The common checks (no points, NaN/inf,
points beyond ``max_range`` dropped and counted) stay in :func:`labelfactory.data.frame.read_points`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from labelfactory.errors import DataError

#: metres; no return of a vehicle LiDAR lies this far from the sensor (nuScenes and KITTI sweeps
#: reach about 100-120 m), so a point beyond it is a corrupt value, not a measurement.
DEFAULT_MAX_RANGE = 1000.0


@dataclass(frozen=True)
class LidarFormat:
    """One point-file format.

    ``dims``: float values per point, the first four ``x, y, z`` (metres, lidar frame) and
    intensity. ``intensity_scale``: factor that maps the raw intensity into ``[0, 1]``.
    ``read(path, fmt)``: the points, ``(P, dims)`` float32; raises :class:`DataError` naming
    the file when it is missing, unreadable or not whole point records. ``max_range``: metres
    from the sensor origin beyond which a point is a corrupt return (dropped at load, counted).
    """

    name: str
    dims: int
    intensity_scale: float
    read: Callable[[Path, "LidarFormat"], np.ndarray]
    description: str = ""
    max_range: float = DEFAULT_MAX_RANGE

    @property
    def record_bytes(self) -> int:
        """Bytes per point of a flat float32 file."""
        return 4 * self.dims


def read_float32_records(path: Path, fmt: LidarFormat) -> np.ndarray:
    """A headerless file of little-endian float32 point records, ``fmt.dims`` values each."""
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except FileNotFoundError:
        raise DataError("lidar file not found", where=path, fix="check the dataset root and that the file was copied") from None
    except OSError as exc:
        raise DataError(f"lidar file unreadable: {exc}", where=path, fix="check permissions / disk") from None
    if raw.size % fmt.dims:
        raise DataError(
            f"lidar file holds {raw.size} float32 values, not a multiple of {fmt.dims} ({fmt.name}): "
            "truncated or wrong format",
            where=path,
            fix="re-copy the file or set the right lidar format",
        )
    return raw.reshape(-1, fmt.dims)


LIDAR_FORMATS: dict[str, LidarFormat] = {}


def register_lidar_format(fmt: LidarFormat) -> LidarFormat:
    """Add a format under ``fmt.name`` (a name can be registered once)."""
    if fmt.name in LIDAR_FORMATS:
        raise ValueError(f"lidar format {fmt.name!r} is already registered")
    LIDAR_FORMATS[fmt.name] = fmt
    return fmt


def lidar_format(name: str, where: object = None) -> LidarFormat:
    """The registered format ``name``; :class:`DataError` at ``where`` for an unknown name."""
    fmt = LIDAR_FORMATS.get(name)
    if fmt is None:
        raise DataError(f"unknown lidar format {name!r}", where=where, fix=f"use one of {sorted(LIDAR_FORMATS)}")
    return fmt


register_lidar_format(LidarFormat("nuscenes_bin", 5, 1.0 / 255.0, read_float32_records,
                                  "x, y, z, intensity (0..255), ring (.pcd.bin)"))
register_lidar_format(LidarFormat("kitti_bin", 4, 1.0, read_float32_records, "x, y, z, reflectance (0..1)"))
