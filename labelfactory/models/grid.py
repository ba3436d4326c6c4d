"""The BEV grid every model of labelfactory works on.

A :class:`BEVGrid` covers ``[x_min, x_max) x [y_min, y_max)`` metres of the LiDAR frame with square
cells of ``cell`` metres. BEV tensors are laid out ``(..., H, W)`` with rows along +y and columns along
+x, so cell ``(iy, ix)`` spans ``x in [x_min + ix*cell, x_min + (ix+1)*cell)`` and the flat index is
``iy * W + ix`` (OpenPCDet's ``ind``). *Continuous cell coordinates* ``(cx, cy) = ((x - x_min)/cell,
(y - y_min)/cell)`` put the centre of cell ``(iy, ix)`` at ``(ix + 0.5, iy + 0.5)``.
"""

from __future__ import annotations

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, model_validator


class BEVGrid(BaseModel):
    """A metric BEV raster. Lengths in metres; ``z_min``/``z_max`` bound the heights models look at."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    #: lower edge of the grid along the LiDAR x axis, metres.
    x_min: float = -51.2
    #: upper edge along x, metres (x_max - x_min must be a whole number of cells).
    x_max: float = 51.2
    #: lower edge of the grid along the LiDAR y axis, metres.
    y_min: float = -51.2
    #: upper edge along y, metres (y_max - y_min must be a whole number of cells).
    y_max: float = 51.2
    #: lowest height the model looks at (points below are cropped), metres.
    z_min: float = -5.0
    #: highest height the model looks at (points above are cropped), metres.
    z_max: float = 3.0
    #: side of a square BEV cell, metres.
    cell: float = 0.8

    @model_validator(mode="after")
    def _check(self) -> "BEVGrid":
        if self.cell <= 0:
            raise ValueError(f"cell size must be positive, got {self.cell}")
        for lo, hi, axis in ((self.x_min, self.x_max, "x"), (self.y_min, self.y_max, "y"), (self.z_min, self.z_max, "z")):
            if hi <= lo:
                raise ValueError(f"{axis}_max ({hi}) must exceed {axis}_min ({lo})")
        for lo, hi, axis in ((self.x_min, self.x_max, "x"), (self.y_min, self.y_max, "y")):
            n = (hi - lo) / self.cell
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"{axis} range {hi - lo} m is not a whole number of {self.cell} m cells")
        return self

    @classmethod
    def tiny(cls) -> "BEVGrid":
        """32 x 32 cells of 0.8 m (±12.8 m): the test configuration."""
        return cls(x_min=-12.8, x_max=12.8, y_min=-12.8, y_max=12.8, cell=0.8)

    @property
    def width(self) -> int:
        """Number of cells along x (tensor columns, ``W``)."""
        return int(round((self.x_max - self.x_min) / self.cell))

    @property
    def height(self) -> int:
        """Number of cells along y (tensor rows, ``H``)."""
        return int(round((self.y_max - self.y_min) / self.cell))

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return self.height, self.width

    @property
    def extent(self) -> tuple[float, float]:
        """``(x_max - x_min, y_max - y_min)`` in metres."""
        return self.x_max - self.x_min, self.y_max - self.y_min

    def world_to_cell(self, xy: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Metres ``(..., 2)`` -> continuous cell coordinates ``(..., 2)`` as ``(cx, cy)``."""
        offset = [self.x_min, self.y_min]
        if isinstance(xy, torch.Tensor):
            return (xy[..., :2] - xy.new_tensor(offset)) / self.cell
        return (np.asarray(xy, dtype=np.float64)[..., :2] - np.asarray(offset)) / self.cell

    def cell_to_world(self, cxy: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Continuous cell coordinates ``(..., 2)`` -> metres ``(..., 2)``."""
        offset = [self.x_min, self.y_min]
        if isinstance(cxy, torch.Tensor):
            return cxy[..., :2] * self.cell + cxy.new_tensor(offset)
        return np.asarray(cxy, dtype=np.float64)[..., :2] * self.cell + np.asarray(offset)

    def contains(self, xy: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Mask ``(...)`` of points ``(..., 2)`` that fall inside the grid's BEV range."""
        x, y = xy[..., 0], xy[..., 1]
        return (x >= self.x_min) & (x < self.x_max) & (y >= self.y_min) & (y < self.y_max)

    def cell_centers(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """World ``(x, y)`` of every cell centre, ``(H, W, 2)`` metres."""
        xs = self.x_min + (torch.arange(self.width, dtype=torch.float64) + 0.5) * self.cell
        ys = self.y_min + (torch.arange(self.height, dtype=torch.float64) + 0.5) * self.cell
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        return torch.stack([gx, gy], dim=-1).to(dtype)
