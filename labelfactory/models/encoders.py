"""Feature encoders: a small image CNN, PointPillars-style pillar features, LiDAR occupancy, a BEV U-Net.

All normalisation is GroupNorm so that tiny CPU batches (one or two frames) train and evaluate the same.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from labelfactory.models.grid import BEVGrid

#: Channels of the points the pillar encoder takes: x, y, z (metres, lidar frame), intensity in [0, 1].
POINT_FEATURES = 4


def group_count(channels: int, per_group: int = 8) -> int:
    """The largest number of GroupNorm groups <= channels / per_group that divides ``channels`` (>= 1)."""
    for groups in range(max(1, channels // per_group), 0, -1):
        if channels % groups == 0:
            return groups
    return 1


def conv_block(cin: int, cout: int, stride: int = 1, kernel: int = 3) -> nn.Sequential:
    """``conv(kernel, stride) -> GroupNorm -> ReLU`` (no conv bias)."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.GroupNorm(group_count(cout), cout),
        nn.ReLU(inplace=True),
    )


class ResidualBlock(nn.Module):
    """Two 3x3 conv blocks with an identity shortcut; keeps channels and resolution."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = conv_block(channels, channels)
        self.conv2 = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.GroupNorm(group_count(channels), channels)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.conv2(self.conv1(x)))


class ImageEncoder(nn.Module):
    """Small stride-8 CNN for camera images: (N, 3, H, W) -> (N, out_channels, H/8, W/8).

    Three stride-2 stages of widths ``width``, ``2*width``, ``4*width`` (one residual block each), the
    last two fused FPN-style at stride 8. Input sizes that are multiples of 8 keep feature cells aligned
    with image pixels exactly.
    """

    STRIDE = 8

    def __init__(self, width: int, out_channels: int):
        super().__init__()
        self.stem = conv_block(3, width, stride=2)
        self.stage2 = nn.Sequential(conv_block(width, 2 * width, stride=2), ResidualBlock(2 * width))
        self.stage3 = nn.Sequential(conv_block(2 * width, 4 * width, stride=2), ResidualBlock(4 * width))
        self.stage4 = nn.Sequential(conv_block(4 * width, 4 * width, stride=2), ResidualBlock(4 * width))
        self.out = conv_block(8 * width, out_channels, kernel=1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x8 = self.stage3(self.stage2(self.stem(images)))
        x16 = self.stage4(x8)
        up = F.interpolate(x16, size=x8.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(torch.cat([x8, up], dim=1))


def points_to_cells(points: torch.Tensor, point_batch: torch.Tensor, grid: BEVGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat BEV cell ids ``batch*H*W + iy*W + ix`` of ``points`` (P, >=3) and the in-grid mask (P,).

    Points outside the grid's x/y/z range are outside what the model sees and get ``keep = False``.
    """
    H, W = grid.shape
    cxy = torch.floor(grid.world_to_cell(points[:, :2])).long()
    z = points[:, 2]
    keep = (cxy[:, 0] >= 0) & (cxy[:, 0] < W) & (cxy[:, 1] >= 0) & (cxy[:, 1] < H) & (z >= grid.z_min) & (z < grid.z_max)
    cell = point_batch.long() * (H * W) + cxy[:, 1].clamp(0, H - 1) * W + cxy[:, 0].clamp(0, W - 1)
    return cell, keep


class PillarEncoder(nn.Module):
    """PointPillars pillar feature net with dynamic (unpadded) pillars, scattered to the BEV grid.

    Every point gets its first ``point_features`` columns (``x, y, z, intensity``, then the time lag
    in seconds when 5) and ``(x - x̄, y - ȳ, z - z̄, x - x_c, y - y_c)`` (offsets to its pillar's point
    mean and to the pillar centre), a ``Linear -> LayerNorm -> ReLU`` layer, then a max over the
    points of each pillar. Output (B, channels, H, W); empty pillars are 0.
    """

    def __init__(self, grid: BEVGrid, channels: int, point_features: int = POINT_FEATURES):
        super().__init__()
        self.grid = grid
        self.channels = channels
        self.point_features = point_features
        self.linear = nn.Linear(point_features + 5, channels, bias=False)
        self.norm = nn.LayerNorm(channels)

    def forward(self, points: torch.Tensor, point_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        H, W = self.grid.shape
        cell, keep = points_to_cells(points, point_batch, self.grid)
        pts, cell = points[keep, :self.point_features], cell[keep]
        n_cells = batch_size * H * W
        count = pts.new_zeros(n_cells).index_add_(0, cell, torch.ones_like(pts[:, 0]))
        mean = pts.new_zeros(n_cells, 3).index_add_(0, cell, pts[:, :3]) / count.clamp(min=1)[:, None]
        local = cell % (H * W)
        centre = self.grid.cell_to_world(torch.stack([local % W, local // W], dim=1).to(pts.dtype) + 0.5)
        feats = torch.cat([pts, pts[:, :3] - mean[cell], pts[:, :2] - centre], dim=1)
        feats = F.relu(self.norm(self.linear(feats)))
        bev = feats.new_zeros(n_cells, self.channels)
        bev = bev.scatter_reduce(0, cell[:, None].expand(-1, self.channels), feats, reduce="amax", include_self=False)
        return bev.view(batch_size, H, W, self.channels).permute(0, 3, 1, 2).contiguous()


def lidar_occupancy(points: torch.Tensor, point_batch: torch.Tensor, batch_size: int, grid: BEVGrid, z_bins: int) -> torch.Tensor:
    """Parameter-free LiDAR BEV: per cell and height bin, 1 where any point falls. (B, z_bins, H, W) float."""
    H, W = grid.shape
    cell, keep = points_to_cells(points, point_batch, grid)
    zb = ((points[:, 2] - grid.z_min) / (grid.z_max - grid.z_min) * z_bins).long().clamp(0, z_bins - 1)
    b = cell // (H * W)
    flat = (b * z_bins + zb) * (H * W) + cell % (H * W)
    occ = points.new_zeros(batch_size * z_bins * H * W)
    occ[flat[keep]] = 1.0
    return occ.view(batch_size, z_bins, H, W)


class BEVUNet(nn.Module):
    """A small BEV U-Net: (B, in_channels, H, W) -> (B, out_channels, H, W).

    ``levels`` stride-2 stages (channels doubling, capped at 4x), each with ``blocks`` residual blocks,
    decoded by nearest upsampling, skip concatenation and a 3x3 conv block. ``H`` and ``W`` must be
    divisible by ``2**levels``.
    """

    def __init__(self, in_channels: int, channels: int, out_channels: int, levels: int = 2, blocks: int = 1):
        super().__init__()
        self.levels = levels
        self.inp = nn.Sequential(conv_block(in_channels, channels), *[ResidualBlock(channels) for _ in range(blocks)])
        widths = [channels * min(2**i, 4) for i in range(levels + 1)]
        self.down = nn.ModuleList(
            nn.Sequential(conv_block(widths[i], widths[i + 1], stride=2), *[ResidualBlock(widths[i + 1]) for _ in range(blocks)])
            for i in range(levels)
        )
        self.up = nn.ModuleList(conv_block(widths[i] + widths[i + 1], widths[i]) for i in range(levels))
        self.out = conv_block(channels, out_channels) if out_channels != channels else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        H, W = x.shape[-2:]
        if H % (2**self.levels) or W % (2**self.levels):
            raise ValueError(f"BEV size {H}x{W} must be divisible by {2 ** self.levels}")
        skips = [self.inp(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        y = skips[-1]
        for i in reversed(range(self.levels)):
            y = F.interpolate(y, scale_factor=2, mode="nearest")
            y = self.up[i](torch.cat([skips[i], y], dim=1))
        return self.out(y)
