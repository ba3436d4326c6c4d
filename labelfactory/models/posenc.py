"""2D sinusoidal positional encoding of BEV positions (DETR style, on continuous cell coordinates)."""

from __future__ import annotations

import math

import torch


def sinusoidal_2d(cxy: torch.Tensor, dim: int, grid_shape: tuple[int, int], temperature: float = 10000.0) -> torch.Tensor:
    """Encode continuous cell coordinates ``cxy`` (..., 2) as ``(cx, cy)`` into (..., ``dim``) values in [-1, 1].

    Each axis is scaled to ``[0, 2π]`` over the grid (``grid_shape`` = (H, W)) and gets ``dim/2``
    channels: ``sin``/``cos`` pairs at frequencies ``temperature^(-2i/(dim/2))``. The lowest frequency
    spans the grid once, so every position in the grid has a distinct code. ``dim`` must be a multiple
    of 4. Deterministic (no parameters).
    """
    if dim % 4:
        raise ValueError(f"positional encoding dim must be a multiple of 4, got {dim}")
    H, W = grid_shape
    quarter = dim // 4
    freq = temperature ** (-torch.arange(quarter, dtype=torch.float32, device=cxy.device) / quarter)
    x = cxy[..., 0:1].to(torch.float32) / W * (2 * math.pi)
    y = cxy[..., 1:2].to(torch.float32) / H * (2 * math.pi)
    ax, ay = x * freq, y * freq
    return torch.cat([ax.sin(), ax.cos(), ay.sin(), ay.cos()], dim=-1)


def bev_positional_encoding(grid_shape: tuple[int, int], dim: int) -> torch.Tensor:
    """Encoding of every cell centre of an (H, W) grid, (dim, H, W)."""
    H, W = grid_shape
    gy, gx = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    cxy = torch.stack([gx, gy], dim=-1) + 0.5
    return sinusoidal_2d(cxy, dim, grid_shape).permute(2, 0, 1).contiguous()
