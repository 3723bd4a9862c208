"""PolarNet (Zhang et al., 2020) on a polar bird's-eye-view grid, as the official Annotator code
runs it (``annotator/model/segmentor/bev/polarnet``, its data path ``synlidar_bev.py``).

Each point falls in a cell of a polar grid of ``rho_cells x phi_cells x z_cells`` (distance
from the sensor in the ground plane between ``rho_min`` and ``rho_max`` metres, the angle
around it, the height between ``z_min`` and ``z_max``); points outside the bounds are
clipped into the edge cells. A PointNet encodes each point (its offset from its cell's centre,
its polar coordinates, x, y and intensity); the codes are max-pooled per (distance, angle)
column, at most :data:`MAX_POINTS` points a column (a random choice in training, the first
points in evaluation), compressed to ``z_cells`` channels and laid out as a BEV image. A U-Net
with circular padding along the angle gives ``classes x z_cells`` channels per column: one
row of logits per cell, which every point takes from its own cell.

As the official code: the polar angle is ``atan2(x, y)`` and the cells are ``range / (cells -
1)`` wide; the U-Net's decoder drops blocks of 7 x 7 (DropBlock, p 0.5). ``width`` scales the
PointNet's and the U-Net's channels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from pcal.nn.models import VoxelInput, first_in_groups

#: Points a column encodes at most (the official ``MAX_PT_PER_ENCODE``).
MAX_POINTS = 64
#: The PointNet's layers and the U-Net's levels at width 1.0.
POINTNET = (64, 128, 256, 64)
UNET = (64, 128, 256, 512)
DROPBLOCK = (7, 0.5)


@dataclass(frozen=True)
class PolarGrid:
    """The polar grid: cells along distance, angle and height, and the bounds of distance
    and height (metres; the angle spans the circle)."""

    rho_cells: int = 480
    phi_cells: int = 360
    z_cells: int = 32
    rho_min: float = 3.0
    rho_max: float = 50.0
    z_min: float = -3.0
    z_max: float = 1.5

    def cells(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each point's (P, 3) polar coordinates (rho, phi, z) and (P, 3) int64 cell."""
        polar = torch.stack([xyz[:, :2].norm(dim=1), torch.atan2(xyz[:, 0], xyz[:, 1]),
                             xyz[:, 2]], dim=1)
        low, high = self._bounds(xyz)
        size = (high - low) / (self._shape(xyz) - 1)
        cell = ((torch.minimum(torch.maximum(polar, low), high) - low) / size).floor().long()
        return polar, torch.minimum(cell, self._shape(xyz).long() - 1)

    def point_features(self, point_feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The PointNet's input (P, 9: offset from the cell's centre, rho, phi, z, x, y,
        intensity) and each point's cell (P, 3)."""
        polar, cell = self.cells(point_feats[:, :3])
        low, high = self._bounds(point_feats)
        centre = (cell + 0.5) * (high - low) / (self._shape(point_feats) - 1) + low
        return torch.cat([polar - centre, polar, point_feats[:, :2], point_feats[:, 3:4]],
                         dim=1), cell

    def _bounds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (like.new_tensor([self.rho_min, -math.pi, self.z_min]),
                like.new_tensor([self.rho_max, math.pi, self.z_max]))

    def _shape(self, like: torch.Tensor) -> torch.Tensor:
        return like.new_tensor([self.rho_cells, self.phi_cells, self.z_cells])


class DropBlock(nn.Module):
    """DropBlock (Ghiasi et al., 2018): in training, zero square blocks of ``size`` with
    probability about ``p`` per position, the rest scaled up to keep the mean."""

    def __init__(self, size: int, p: float) -> None:
        super().__init__()
        self.size, self.p = size, p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0:
            return x
        gamma = self.p / self.size ** 2
        seeds = (torch.rand(x.shape[0], 1, *x.shape[2:], device=x.device) < gamma).to(x.dtype)
        dropped = F.max_pool2d(seeds, self.size, stride=1, padding=self.size // 2)
        keep = 1 - dropped
        return x * keep * keep.numel() / keep.sum().clamp_min(1)


class CircularConvs(nn.Module):
    """Two 3x3 convolutions, batch norm and LeakyReLU, padded circularly along the angle
    (the last axis) and with zeros along the distance."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.convs = nn.ModuleList([
            nn.Sequential(nn.Conv2d(c, cout, 3, padding=(1, 0)), nn.BatchNorm2d(cout),
                          nn.LeakyReLU(inplace=True)) for c in (cin, cout)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            x = conv(F.pad(x, (1, 1, 0, 0), mode="circular"))
        return x


class Up(nn.Module):
    """Bilinear upsampling by two, joined with the skip, two circular convolutions,
    DropBlock."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.convs = CircularConvs(cin, cout)
        self.drop = DropBlock(*DROPBLOCK)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        dy, dx = skip.shape[2] - x.shape[2], skip.shape[3] - x.shape[3]
        x = F.pad(x, (dx // 2, dx - dx // 2, dy // 2, dy - dy // 2))
        return self.drop(self.convs(torch.cat([skip, x], dim=1)))


class BevUNet(nn.Module):
    """The BEV U-Net: input batch norm, four max-pooled levels down, four up."""

    def __init__(self, cin: int, cout: int, width: float) -> None:
        super().__init__()
        c = [max(4, round(ch * width)) for ch in UNET]
        self.inc = nn.Sequential(nn.BatchNorm2d(cin), CircularConvs(cin, c[0]))
        self.down = nn.ModuleList([nn.Sequential(nn.MaxPool2d(2), CircularConvs(a, b))
                                   for a, b in zip(c, [*c[1:], c[3]])])
        self.up = nn.ModuleList([Up(2 * c[3], c[2]), Up(2 * c[2], c[1]), Up(2 * c[1], c[0]),
                                 Up(2 * c[0], c[0])])
        self.out = nn.Conv2d(c[0], cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = [self.inc(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        x = skips.pop()
        for up in self.up:
            x = up(x, skips.pop())
        return self.out(x)


class PolarNet(nn.Module):
    """PolarNet on each scan's polar BEV grid (:class:`PolarGrid`); C logits per point."""

    def __init__(self, in_channels: int, num_classes: int, width: float = 1.0,
                 polar_rho_cells: int = PolarGrid.rho_cells,
                 polar_phi_cells: int = PolarGrid.phi_cells,
                 polar_z_cells: int = PolarGrid.z_cells, polar_rho_min: float = PolarGrid.rho_min,
                 polar_rho_max: float = PolarGrid.rho_max, polar_z_min: float = PolarGrid.z_min,
                 polar_z_max: float = PolarGrid.z_max) -> None:
        super().__init__()
        if in_channels != 4:
            raise ValueError("PolarNet takes points of x, y, z, intensity")
        self.grid = PolarGrid(polar_rho_cells, polar_phi_cells, polar_z_cells, polar_rho_min,
                              polar_rho_max, polar_z_min, polar_z_max)
        self.num_classes = num_classes
        c = [max(4, round(ch * width)) for ch in POINTNET]
        layers: list[nn.Module] = [nn.BatchNorm1d(9)]
        for a, b in zip([9, *c[:2]], c[:3]):
            layers += [nn.Linear(a, b), nn.BatchNorm1d(b), nn.ReLU(inplace=True)]
        self.pointnet = nn.Sequential(*layers, nn.Linear(c[2], c[3]))
        self.compress = nn.Sequential(nn.Linear(c[3], polar_z_cells), nn.ReLU())
        self.unet = BevUNet(polar_z_cells, num_classes * polar_z_cells, width)

    def forward(self, batch: VoxelInput) -> torch.Tensor:
        g = self.grid
        scan, scans = batch.point_scans()
        features, cell = g.point_features(batch.point_feats)
        column = (scan * g.rho_cells + cell[:, 0]) * g.phi_cells + cell[:, 1]
        order = (torch.randperm(len(column), device=column.device) if self.training
                 else torch.arange(len(column), device=column.device))
        kept = first_in_groups(column, MAX_POINTS, order)
        codes = self.pointnet(features[kept])
        columns, slot = torch.unique(column[kept], return_inverse=True)
        pooled = codes.new_full((len(columns), codes.shape[1]), -torch.inf)
        pooled = pooled.scatter_reduce(0, slot[:, None].expand_as(codes), codes, "amax")
        image = codes.new_zeros(scans * g.rho_cells * g.phi_cells, g.z_cells)
        image = image.index_copy(0, columns, self.compress(pooled))
        image = image.view(scans, g.rho_cells, g.phi_cells, g.z_cells).permute(0, 3, 1, 2)
        image = F.max_pool2d(image, 3, stride=1, padding=1)  # the official local pooling
        logits = self.unet(image.contiguous())  # (B, Z x C, rho, phi): height-major
        logits = logits.view(scans, g.z_cells, self.num_classes, g.rho_cells, g.phi_cells)
        flat = logits.permute(0, 3, 4, 2, 1).reshape(-1, self.num_classes)
        index = column * g.z_cells + cell[:, 2]
        return flat.index_select(0, index)
