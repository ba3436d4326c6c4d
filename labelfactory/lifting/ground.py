"""Ground estimation from one LiDAR sweep: a robust plane plus a smooth local height grid.

1. The sweep (points between ``min_range`` and ``max_range`` metres of the sensor, in BEV) is
   binned into ``cell`` x ``cell`` metre BEV cells; each cell's ground candidate is its
   ``low_rank``-th lowest z (robust to a few multipath points below the road).
2. A plane is fitted by RANSAC to the cell candidates (normal within ``max_tilt_deg`` of +z; inlier
   band ``ransac_band`` m), then refined by least squares on its inliers.
3. Local relief: each cell's residual to the plane is kept when it is within ``max_residual`` of
   the plane and not more than ``step_tolerance`` above the lowest residual of its 5 x 5
   neighbourhood (rejects cells whose lowest return is a car roof or a wall). Accepted residuals
   are smoothed and extrapolated into empty cells by normalised Gaussian convolution
   (``smooth_cells``); far from any accepted cell the plane alone is used.

``GroundModel.height_at(xy)`` interpolates bilinearly; ``is_ground(points)`` marks points less
than ``tolerance`` metres above it. Everything is vectorised (one sort, a batched RANSAC, scipy
filters); a 35k-point nuScenes sweep takes a few milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

from labelfactory.errors import DataError


class GroundParams(BaseModel):
    """Knobs of :func:`estimate_ground` (metres unless stated; see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: side of the BEV cells the sweep is binned into, metres (one ground candidate each).
    cell: float = Field(2.0, gt=0)
    #: returns nearer than this (BEV distance to the sensor, metres) are left out of the fit.
    min_range: float = Field(3.0, ge=0)
    #: returns farther than this (BEV distance, metres) are left out of the fit.
    max_range: float = Field(80.0, gt=0)
    #: the cell's ground candidate is its (low_rank + 1)-th lowest return.
    low_rank: int = Field(1, ge=0)
    #: RANSAC plane hypotheses tried.
    ransac_iterations: int = Field(128, ge=1)
    #: RANSAC inlier band around the plane, metres.
    ransac_band: float = Field(0.25, gt=0)
    #: the plane's normal must be within this of +z, degrees.
    max_tilt_deg: float = Field(12.0, gt=0, lt=90)
    #: a cell's residual to the plane joins the local relief only within this, metres.
    max_residual: float = Field(0.5, gt=0)
    #: a residual joins only when at most this above the lowest residual of its 5 x 5 neighbourhood (rejects
    #: roofs, walls), metres.
    step_tolerance: float = Field(0.3, ge=0)
    #: Gaussian sigma (cells) that smooths the relief and extends it into empty cells.
    smooth_cells: float = Field(1.5, gt=0)
    #: returns less than this above the ground are ground.
    tolerance: float = Field(0.25, ge=0)
    #: seed of the RANSAC sampling.
    seed: int = 0


@dataclass(frozen=True)
class GroundModel:
    """Ground height ``z = plane(x, y) + relief(x, y)`` in the lidar frame.

    ``plane`` (3,): ``z = a x + b y + c``. ``relief`` (H, W) residuals on the grid whose cell
    ``(i, j)`` centre is ``origin + (j + 0.5, i + 0.5) * cell``. ``tolerance``: points less than
    this above the ground are ground. ``fitted``: False when the sweep had too few points and the
    model is the fallback plane.
    """

    plane: np.ndarray
    origin: np.ndarray
    cell: float
    relief: np.ndarray
    tolerance: float
    fitted: bool = True

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Ground z at BEV positions ``xy`` (..., 2) -> (...,)."""
        xy = np.asarray(xy, dtype=np.float64)
        flat = xy.reshape(-1, 2)
        base = self.plane[0] * flat[:, 0] + self.plane[1] * flat[:, 1] + self.plane[2]
        if self.relief.size:
            col = (flat[:, 0] - self.origin[0]) / self.cell - 0.5
            row = (flat[:, 1] - self.origin[1]) / self.cell - 0.5
            base = base + ndimage.map_coordinates(self.relief, [row, col], order=1, mode="nearest")
        return base.reshape(xy.shape[:-1])

    def height_above(self, points: np.ndarray) -> np.ndarray:
        """Height of ``points`` (P, >=3) above the ground, (P,) metres."""
        pts = np.asarray(points, dtype=np.float64)
        return pts[:, 2] - self.height_at(pts[:, :2])

    def is_ground(self, points: np.ndarray) -> np.ndarray:
        """Bool (P,): points less than ``tolerance`` above the ground (or below it)."""
        return self.height_above(points) < self.tolerance


def flat_ground(z: float, tolerance: float = 0.25) -> GroundModel:
    """A horizontal ground at height ``z`` (used as a fallback and in tests)."""
    return GroundModel(np.array([0.0, 0.0, float(z)]), np.zeros(2), 1.0, np.zeros((0, 0)), tolerance, fitted=False)


def _cell_candidates(xy: np.ndarray, z: np.ndarray, cell: float,
                     rank: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per occupied cell: its (row, col), and the ``rank``-th lowest point (xy, z)."""
    lo = np.floor(xy.min(axis=0) / cell) * cell
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    width = int(ij[:, 0].max()) + 1
    key = ij[:, 1] * width + ij[:, 0]
    # Sort by (cell, z) with one float sort: z, mapped into [0, 0.5), is the fraction of the key.
    span = float(z.max() - z.min()) + 1.0
    order = np.argsort(key + (z - z.min()) * (0.5 / span))
    key_sorted = key[order]
    starts = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])
    counts = np.diff(np.r_[starts, key_sorted.size])
    pick = order[starts + np.minimum(rank, counts - 1)]
    cells = np.stack([key_sorted[starts] // width, key_sorted[starts] % width], axis=1)
    return lo, cells, xy[pick], z[pick]


def _ransac_plane(xy: np.ndarray, z: np.ndarray, p: GroundParams) -> np.ndarray:
    """Robust plane ``z = a x + b y + c`` (3,) of candidate points, batched RANSAC + LSQ refit."""
    rng = np.random.default_rng(p.seed)
    n = z.size
    pts = np.column_stack([xy, z])
    tri = pts[rng.integers(0, n, size=(p.ransac_iterations, 3))]  # (I, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normal, axis=1)
    good = (norm > 1e-9) & (np.abs(normal[:, 2]) >= norm * np.cos(np.deg2rad(p.max_tilt_deg)))
    if not good.any():
        c = np.median(z)
        return np.array([0.0, 0.0, c])
    normal = normal[good] / norm[good, None]
    offset = -(normal * tri[good, 0]).sum(axis=1)
    dist = np.abs(pts @ normal.T + offset[None])  # (n, I)
    inliers = dist < p.ransac_band
    best = inliers[:, int(np.argmax(inliers.sum(axis=0)))]
    A = np.column_stack([xy[best], np.ones(int(best.sum()))])
    coef, *_ = np.linalg.lstsq(A, z[best], rcond=None)
    return coef


def _nan_gaussian(values: np.ndarray, valid: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalised convolution: Gaussian-weighted mean of the valid cells and the weight map."""
    num = ndimage.gaussian_filter(np.where(valid, values, 0.0), sigma, mode="constant")
    den = ndimage.gaussian_filter(valid.astype(np.float64), sigma, mode="constant")
    return np.divide(num, den, out=np.zeros_like(num), where=den > 1e-6), den


def estimate_ground(points: np.ndarray, params: GroundParams = GroundParams(), where: str = "points") -> GroundModel:
    """Fit a :class:`GroundModel` to a sweep ``points`` (P, >=3), lidar frame.

    Raises :class:`DataError` (naming ``where``) for non-finite input. With fewer than 10
    usable cells the model is a horizontal plane at the 5th percentile height (``fitted=False``).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(f"points must have shape (P, >=3), got {pts.shape}", where=where,
                        fix="pass the sweep as an (P, C) array with x, y, z first")
    if not np.isfinite(pts[:, :3].sum()) and not np.all(np.isfinite(pts[:, :3])):
        raise DataError("points have NaN/inf coordinates", where=where, fix="drop non-finite points first")
    range2 = pts[:, 0] ** 2 + pts[:, 1] ** 2
    use = (range2 >= params.min_range ** 2) & (range2 <= params.max_range ** 2)
    if use.sum() < 30:
        z0 = float(np.percentile(pts[:, 2], 5)) if pts.shape[0] else 0.0
        return flat_ground(z0, params.tolerance)
    xy, z = pts[use, :2], pts[use, 2]
    lo, cells, cxy, cz = _cell_candidates(xy, z, params.cell, params.low_rank)
    if cz.size < 10:
        return flat_ground(float(np.percentile(z, 5)), params.tolerance)
    plane = _ransac_plane(cxy, cz, params)
    shape = tuple(cells.max(axis=0) + 1)
    resid = np.full(shape, np.inf)
    resid[cells[:, 0], cells[:, 1]] = cz - (plane[0] * cxy[:, 0] + plane[1] * cxy[:, 1] + plane[2])
    floor = ndimage.minimum_filter(resid, size=5, mode="constant", cval=np.inf)
    valid = np.isfinite(resid) & (np.abs(resid) <= params.max_residual) & (resid <= floor + params.step_tolerance)
    relief, weight = _nan_gaussian(np.where(valid, resid, 0.0), valid, params.smooth_cells)
    # Fade to the plane where no accepted cell is near (weight ~ 0).
    relief = relief * np.clip(weight / 0.05, 0.0, 1.0)
    return GroundModel(plane, lo, params.cell, relief, params.tolerance)
