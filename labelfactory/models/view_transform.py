"""Parameter-free camera -> BEV lifting in the style of Simple-BEV (Harley et al., 2023).

Every BEV cell column is sampled at ``Z`` heights; each 3D sample point is projected into every
camera (``p_cam = lidar2cam @ p``, ``uv = K p_cam / z``) and the camera's feature map is bilinearly
sampled there (``grid_sample``). Samples behind a camera (depth <= ``MIN_DEPTH``) or outside its image
are invalid; the BEV feature is the mean over the valid cameras (0 where none sees the point). The
``Z`` heights are folded into channels: the output is (B, C*Z, H, W) with channel ``c*Z + z``.
Sampling is bilinear with ``grid_sample``'s ``align_corners=False`` / ``padding_mode="border"``
semantics, evaluated only at the valid (sample, camera) pairs.

Pixel convention: OpenCV intrinsics put the centre of pixel ``(0, 0)`` at ``uv = (0, 0)``; with
``align_corners=False`` the normalised coordinate is ``(u + 0.5) / W * 2 - 1``, so any feature map that
covers the image with a whole stride samples the right place.
"""

from __future__ import annotations

import torch

from labelfactory.geometry.projection import MIN_DEPTH
from labelfactory.models.grid import BEVGrid


def lift_heights(grid: BEVGrid, count: int) -> torch.Tensor:
    """``count`` sample heights at the centres of equal bins of ``[z_min, z_max)``, (Z,) metres."""
    step = (grid.z_max - grid.z_min) / count
    return grid.z_min + step * (torch.arange(count, dtype=torch.float32) + 0.5)


def sample_points(grid: BEVGrid, heights: torch.Tensor) -> torch.Tensor:
    """3D lidar-frame sample points of every cell column, (Z, H, W, 3) metres."""
    centres = grid.cell_centers().to(heights.device)  # (H, W, 2)
    Z = heights.shape[0]
    H, W = grid.shape
    xy = centres.expand(Z, H, W, 2)
    z = heights.view(Z, 1, 1, 1).expand(Z, H, W, 1).to(centres.dtype)
    return torch.cat([xy, z], dim=-1)


def project_to_cameras(
    points: torch.Tensor, intrinsics: torch.Tensor, lidar2cam: torch.Tensor, image_size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised image coordinates of ``points`` (P, 3) in every camera.

    ``intrinsics`` (B, N, 3, 3) and ``lidar2cam`` (B, N, 4, 4) of images of ``image_size`` = (W, H)
    pixels. Returns ``grid`` (B, N, P, 2) in ``grid_sample``'s [-1, 1] convention and ``valid``
    (B, N, P) bool (in front of the camera and inside the image).
    """
    W, H = image_size
    R = lidar2cam[..., :3, :3].to(points.dtype)
    t = lidar2cam[..., :3, 3].to(points.dtype)
    cam = torch.einsum("bnij,pj->bnpi", R, points) + t[:, :, None, :]
    depth = cam[..., 2]
    pix = torch.einsum("bnij,bnpj->bnpi", intrinsics.to(points.dtype), cam)
    safe = torch.where(depth.abs() < 1e-6, torch.full_like(depth, 1e-6), depth)
    u = pix[..., 0] / safe
    v = pix[..., 1] / safe
    gx = (u + 0.5) / W * 2 - 1
    gy = (v + 0.5) / H * 2 - 1
    valid = (depth > MIN_DEPTH) & (gx >= -1) & (gx <= 1) & (gy >= -1) & (gy <= 1)
    return torch.stack([gx, gy], dim=-1), valid


def bilinear_gather(features: torch.Tensor, image: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``features`` (I, C, Hf, Wf) at ``grid`` (M, 2) in [-1, 1] of images ``image`` (M,).

    Equals ``grid_sample(..., align_corners=False, padding_mode="border")`` at those points, but touches
    only the M requested samples. Returns (M, C); differentiable w.r.t. ``features``.
    """
    I, C, Hf, Wf = features.shape
    flat = features.permute(0, 2, 3, 1).reshape(I * Hf * Wf, C)
    x = (((grid[:, 0] + 1) * Wf - 1) / 2).clamp(0, Wf - 1)
    y = (((grid[:, 1] + 1) * Hf - 1) / 2).clamp(0, Hf - 1)
    x0, y0 = x.floor(), y.floor()
    wx, wy = (x - x0)[:, None].to(features.dtype), (y - y0)[:, None].to(features.dtype)
    x0, y0 = x0.long(), y0.long()
    x1, y1 = (x0 + 1).clamp(max=Wf - 1), (y0 + 1).clamp(max=Hf - 1)
    base = image.long() * (Hf * Wf)

    def at(yy: torch.Tensor, xx: torch.Tensor) -> torch.Tensor:
        return flat.index_select(0, base + yy * Wf + xx)

    return (1 - wy) * ((1 - wx) * at(y0, x0) + wx * at(y0, x1)) + wy * ((1 - wx) * at(y1, x0) + wx * at(y1, x1))


def lift_to_bev(
    features: torch.Tensor,
    intrinsics: torch.Tensor,
    lidar2cam: torch.Tensor,
    camera_valid: torch.Tensor,
    image_size: tuple[int, int],
    grid: BEVGrid,
    heights: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lift camera feature maps to the BEV grid.

    ``features`` (B, N, C, Hf, Wf) of images of ``image_size`` = (W, H); ``intrinsics`` (B, N, 3, 3) of
    those images; ``lidar2cam`` (B, N, 4, 4); ``camera_valid`` (B, N) bool (False for padding cameras);
    ``heights`` (Z,) metres. Returns ``bev`` (B, C*Z, H, W) and ``coverage`` (B, 1, H, W), the fraction of
    the column's samples seen by at least one camera. Only the valid (sample, camera) pairs are
    sampled (each camera sees a fraction of the grid), so cost and memory scale with what is seen.
    """
    B, N, C, Hf, Wf = features.shape
    H, W = grid.shape
    Z = heights.shape[0]
    pts = sample_points(grid, heights).reshape(-1, 3)
    P = pts.shape[0]
    uv, valid = project_to_cameras(pts, intrinsics, lidar2cam, image_size)
    valid = valid & camera_valid[:, :, None].bool()
    b, n, p = torch.nonzero(valid, as_tuple=True)
    values = bilinear_gather(features.reshape(B * N, C, Hf, Wf), b * N + n, uv[b, n, p])
    target = b * P + p
    total = values.new_zeros(B * P, C).index_add_(0, target, values)
    count = values.new_zeros(B * P).index_add_(0, target, values.new_ones(target.shape[0]))  # exact integer counts
    mean = total / count.clamp(min=1.0)[:, None]
    bev = mean.view(B, Z, H, W, C).permute(0, 4, 1, 2, 3).reshape(B, C * Z, H, W)
    coverage = (count > 0).to(features.dtype).view(B, Z, H, W).mean(dim=1, keepdim=True)
    return bev, coverage
