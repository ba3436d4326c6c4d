"""The one in-memory frame model every adapter produces and every stage consumes.

A :class:`Frame` references its sensor files by path; points are loaded on demand with
:func:`load_points` and validated (shape, finiteness) with a message naming the file; points
beyond ``dataset.max_range`` (default: the format's ``max_range``) are dropped there
(:func:`read_points` also counts them).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from labelfactory.data.lidar import lidar_format
from labelfactory.data.sweeps import Sweep, accumulate
from labelfactory.errors import DataError
from labelfactory.geometry.boxes import BOX_DIM


@dataclass(frozen=True)
class Camera:
    """One camera of a frame.

    ``K``: (3, 3) intrinsics in pixels. ``lidar2cam``: (4, 4), ``p_cam = lidar2cam @ p_lidar``,
    camera frame = OpenCV (x right, y down, z forward). ``width``/``height`` in pixels.
    """

    name: str
    image_path: str
    K: np.ndarray
    lidar2cam: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        T = np.asarray(self.lidar2cam, dtype=np.float64)
        where = f"camera {self.name} ({self.image_path})"
        for name, mat, shape in (("intrinsics K", K, (3, 3)), ("lidar2cam", T, (4, 4))):
            if mat.shape != shape:
                raise DataError(f"{name} must be a {shape[0]}x{shape[1]} matrix, got shape {mat.shape}", where=where,
                                fix="check the calibration (calibrated_sensor / calib file) of this camera")
            if not np.all(np.isfinite(mat)):
                raise DataError(f"{name} has NaN/inf entries", where=where,
                                fix="check the calibration (calibrated_sensor / calib file) of this camera")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise DataError(f"image size must be positive, got {self.width}x{self.height}", where=where,
                            fix="check the dataset's image size")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "lidar2cam", T)


@dataclass(frozen=True)
class GTBoxes:
    """Ground-truth boxes of a frame. ``boxes`` (N, 7) in the box convention; ``classes`` (N,)
    detection-class names; ``num_points`` (N,) LiDAR points in each box; ``ids`` (N,) stable
    per-dataset annotation ids (nuScenes annotation token, ``<frame>:<k>`` elsewhere);
    ``velocity`` (N, 2) m/s in the lidar frame (NaN when unknown); ``attributes`` (N,) nuScenes
    attribute names, '' where the dataset gives none (None: '' for every box)."""

    boxes: np.ndarray
    classes: np.ndarray
    num_points: np.ndarray
    ids: np.ndarray
    velocity: np.ndarray | None = None
    attributes: np.ndarray | None = None

    def __post_init__(self) -> None:
        b = np.asarray(self.boxes, dtype=np.float64).reshape(-1, BOX_DIM)
        n = b.shape[0]
        for name in ("classes", "num_points", "ids"):
            if len(getattr(self, name)) != n:
                raise DataError(f"GT {name} has {len(getattr(self, name))} entries for {n} boxes")
        vel = np.full((n, 2), np.nan) if self.velocity is None else np.asarray(self.velocity, dtype=np.float64).reshape(n, 2)
        object.__setattr__(self, "boxes", b)
        object.__setattr__(self, "classes", np.asarray(self.classes, dtype=object))
        object.__setattr__(self, "num_points", np.asarray(self.num_points, dtype=np.int64))
        object.__setattr__(self, "ids", np.asarray(self.ids, dtype=object))
        object.__setattr__(self, "velocity", vel)
        attrs = np.full(n, "", dtype=object) if self.attributes is None else np.asarray(self.attributes, dtype=object)
        if attrs.shape != (n,):
            raise DataError(f"GT attributes has {attrs.size} entries for {n} boxes")
        object.__setattr__(self, "attributes", attrs)

    def __len__(self) -> int:
        return self.boxes.shape[0]

    @classmethod
    def empty(cls) -> "GTBoxes":
        return cls(np.zeros((0, BOX_DIM)), np.zeros(0, dtype=object), np.zeros(0, np.int64), np.zeros(0, dtype=object))

    def select(self, mask: np.ndarray) -> "GTBoxes":
        return GTBoxes(self.boxes[mask], self.classes[mask], self.num_points[mask], self.ids[mask], self.velocity[mask],
                       self.attributes[mask])


@dataclass(frozen=True)
class Frame:
    """One LiDAR keyframe sweep (with its past sweeps) with its cameras and (optional) GT.

    ``lidar2ego`` / ``ego2global``: (4, 4) poses, identity when the dataset has none.
    ``timestamp``: microseconds. ``lidar_format``: a name in :data:`labelfactory.data.lidar.LIDAR_FORMATS`.
    ``nsweeps``: ``dataset.sweeps``, the clouds :meth:`points` accumulates (1: the keyframe file
    alone, as read); ``sweeps``: the past sweeps it accumulates, newest first, at most
    ``nsweeps - 1`` (fewer at the start of a scene). See :mod:`labelfactory.data.sweeps`.
    ``max_range``: metres, ``dataset.max_range``: :meth:`points` drops points farther from the
    sensor (None: the LiDAR format's ``max_range``).
    """

    frame_id: str
    scene_id: str
    timestamp: int
    lidar_path: str
    lidar_format: str
    cameras: tuple[Camera, ...]
    gt: GTBoxes = field(default_factory=GTBoxes.empty)
    lidar2ego: np.ndarray = field(default_factory=lambda: np.eye(4))
    ego2global: np.ndarray = field(default_factory=lambda: np.eye(4))
    dataset: str = ""
    nsweeps: int = 1
    sweeps: tuple[Sweep, ...] = ()
    max_range: float | None = None

    def __post_init__(self) -> None:
        if int(self.nsweeps) < 1:
            raise DataError(f"dataset.sweeps must be >= 1 (it counts the keyframe), got {self.nsweeps}",
                            where=f"frame {self.frame_id}", fix="set dataset.sweeps = 1 (the keyframe alone) or more")
        if len(self.sweeps) > int(self.nsweeps) - 1:
            raise DataError(f"frame holds {len(self.sweeps)} past sweeps, dataset.sweeps = {self.nsweeps} allows "
                            f"{int(self.nsweeps) - 1}", where=f"frame {self.frame_id}",
                            fix="pass at most dataset.sweeps - 1 past sweeps (the newest) to the frame")
        object.__setattr__(self, "nsweeps", int(self.nsweeps))
        object.__setattr__(self, "sweeps", tuple(self.sweeps))

    def camera(self, name: str) -> Camera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise DataError(f"frame has no camera {name!r} (has {[c.name for c in self.cameras]})", where=f"frame {self.frame_id}")

    def points(self) -> np.ndarray:
        """The frame's LiDAR points in its lidar frame, (P, C) float32, C the format's ``dims``
        (x, y, z, intensity, ...): the keyframe file with ``nsweeps = 1``, else the keyframe and
        its past sweeps accumulated (:meth:`points_and_lag`)."""
        if self.nsweeps == 1:
            return load_points(self.lidar_path, self.lidar_format, self.max_range)
        return self.points_and_lag()[0]

    def points_and_lag(self) -> tuple[np.ndarray, np.ndarray]:
        """``(points, lag)``: :meth:`points` and each point's time lag (P,) float64, seconds before
        the keyframe (0 for the keyframe's own points, and for every point with ``nsweeps = 1``)."""
        key = load_points(self.lidar_path, self.lidar_format, self.max_range)
        if self.nsweeps == 1:
            return key, np.zeros(key.shape[0])
        past = [load_points(s.lidar_path, self.lidar_format, self.max_range) for s in self.sweeps]
        return accumulate(key, self.timestamp, self.sweeps, past)

    def with_sweeps(self, sweeps: int | None) -> "Frame":
        """This frame reading only its newest ``sweeps`` LiDAR clouds: the keyframe and the
        ``sweeps - 1`` past sweeps of smallest time lag (fewer where the frame holds fewer), for a
        stage's ``sweeps`` key. None or ``nsweeps``: the frame itself; 1: the keyframe file alone,
        as read with ``dataset.sweeps = 1`` (no ``remove_close``).

        Raises :class:`DataError` when ``sweeps`` is below 1 or above ``nsweeps`` (the past sweeps
        the dataset did not accumulate are not there to read)."""
        if sweeps is None or int(sweeps) == self.nsweeps:
            return self
        k = int(sweeps)
        where = f"frame {self.frame_id}"
        if k < 1:
            raise DataError(f"a stage's sweeps must be >= 1 (it counts the keyframe), got {k}", where=where,
                            fix="set the stage's sweeps key (e.g. gbs.sweeps) to 1 or more, or unset it")
        if k > self.nsweeps:
            raise DataError(f"a stage asks for {k} LiDAR sweeps but the dataset accumulates dataset.sweeps = "
                            f"{self.nsweeps}", where=where,
                            fix=f"raise dataset.sweeps to {k}, or set the stage's sweeps key (e.g. gbs.sweeps) "
                                f"to at most {self.nsweeps} (unset: all of them)")
        newest = sorted(range(len(self.sweeps)), key=lambda i: -self.sweeps[i].timestamp)[: k - 1]
        return replace(self, nsweeps=k, sweeps=tuple(self.sweeps[i] for i in sorted(newest)))


def load_points(path: str | Path, fmt: str, max_range: float | None = None) -> np.ndarray:
    """Read and validate a LiDAR file. Returns (P, C) float32, C = the format's ``dims``: the
    points of :func:`read_points`."""
    return read_points(path, fmt, max_range)[0]


def read_points(path: str | Path, fmt: str, max_range: float | None = None) -> tuple[np.ndarray, int]:
    """Read and validate a LiDAR file: ``(points (P, C) float32, dropped)``, C = the format's
    ``dims``, ``dropped`` the number of points farther than ``max_range`` (metres, Euclidean from
    the sensor origin; None: the format's ``max_range``), which are left out (the others keep
    their order; the array is the file's own when none is dropped).

    Raises :class:`DataError` naming the file when the format is unknown, or the file is missing,
    truncated (size not a multiple of the point record), empty, holds NaN/inf coordinates or
    intensities, or has no point within ``max_range``.
    """
    path = Path(path)
    pts = (spec := lidar_format(fmt, where=path)).read(path, spec)
    if pts.shape[0] == 0:
        raise DataError("lidar file has no points", where=path, fix="drop this frame or re-export the sweep")
    bad = ~np.all(np.isfinite(pts[:, :4]), axis=1)
    if bad.any():
        raise DataError(
            f"{int(bad.sum())} of {pts.shape[0]} points have NaN/inf values",
            where=path,
            fix="clean the sweep (drop non-finite points) or drop the frame",
        )
    limit = spec.max_range if max_range is None else float(max_range)
    xyz = pts[:, :3].astype(np.float64)  # float32 squares of corrupt values (1e30) would overflow
    far = np.einsum("ij,ij->i", xyz, xyz) > limit ** 2
    if not far.any():
        return pts, 0
    if far.all():
        raise DataError(f"all {pts.shape[0]} points lie farther than {limit:g} m from the sensor", where=path,
                        fix="check the sweep's units (metres) and format, set dataset.max_range, or drop the frame")
    return pts[~far], int(far.sum())
