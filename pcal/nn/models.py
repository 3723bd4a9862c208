"""MinkUNet and SPVCNN (SPVNAS style) on pcal's sparse convolutions.

Both take a :class:`VoxelInput` (voxels at the training grid plus each point's voxel) and return
C logits per point.

Voxel features reach the points through ``index_select``, never ``feats[index]``: on the CPU
the backward of advanced indexing adds the gradients of points that share a voxel with
parallel atomic adds, in an order that varies from run to run (the same seed and threads
trained to another model), while ``index_select``'s (``index_add_``) adds them in order.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from pcal.nn.ops import BatchNorm, DownConv3d, ReLU, Sequential, SubmanifoldConv3d, UpConv3d
from pcal.nn.sparse import SparseTensor

#: Channels of stem, 4 down stages and 4 up stages at width 1.0.
CHANNELS = (32, 32, 64, 128, 256, 256, 128, 96, 96)


@dataclass
class VoxelInput:
    """A batch of voxelized scans: ``coords`` (V, 4) (batch, x, y, z), voxel ``feats`` (V, F),
    each point's voxel ``inverse`` (P,) and its own ``point_feats`` (P, F)."""

    coords: torch.Tensor
    feats: torch.Tensor
    inverse: torch.Tensor
    point_feats: torch.Tensor

    def to(self, device: str | torch.device) -> VoxelInput:
        """The batch on ``device``."""
        return VoxelInput(*(t.to(device, non_blocking=True) for t in
                            (self.coords, self.feats, self.inverse, self.point_feats)))

    def point_scans(self) -> tuple[torch.Tensor, int]:
        """Each point's scan in the batch (P,), and the number of scans."""
        scans = int(self.coords[:, 0].max()) + 1 if len(self.coords) else 0
        return self.coords[:, 0].index_select(0, self.inverse), scans


def first_in_groups(group: torch.Tensor, keep: int, order: torch.Tensor) -> torch.Tensor:
    """(P,) bool: at most ``keep`` points of each ``group`` (P,), the first ones in ``order``
    (a permutation of the points): a range image's nearest point of each pixel, the points a
    BEV column encodes."""
    order = order[torch.argsort(group[order], stable=True)]
    sorted_group = group[order]
    starts = torch.ones(len(order), dtype=torch.bool, device=group.device)
    starts[1:] = sorted_group[1:] != sorted_group[:-1]
    position = torch.arange(len(order), device=group.device)
    rank = position - torch.cummax(torch.where(starts, position, 0), dim=0).values
    kept = torch.zeros(len(order), dtype=torch.bool, device=group.device)
    kept[order] = rank < keep
    return kept


def _conv_bn_relu(cin: int, cout: int) -> Sequential:
    return Sequential(SubmanifoldConv3d(cin, cout, 3), BatchNorm(cout), ReLU(True))


class ResidualBlock(nn.Module):
    """Two 3x3x3 submanifold convolutions with a (1x1x1 where channels change) shortcut."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.main = Sequential(SubmanifoldConv3d(cin, cout, 3), BatchNorm(cout), ReLU(True),
                               SubmanifoldConv3d(cout, cout, 3), BatchNorm(cout))
        self.shortcut = (nn.Identity() if cin == cout else
                         Sequential(SubmanifoldConv3d(cin, cout, 1), BatchNorm(cout)))
        self.relu = ReLU(True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.relu(x.with_feats(self.main(x).feats + self.shortcut(x).feats))


class _Down(Sequential):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(DownConv3d(cin, cin), BatchNorm(cin), ReLU(True),
                         ResidualBlock(cin, cout), ResidualBlock(cout, cout))


class _Up(nn.Module):
    """Transposed convolution, concatenation with the encoder's skip, two residual blocks."""

    def __init__(self, cin: int, cskip: int, cout: int) -> None:
        super().__init__()
        self.up = Sequential(UpConv3d(cin, cout), BatchNorm(cout), ReLU(True))
        self.blocks = nn.Sequential(ResidualBlock(cout + cskip, cout), ResidualBlock(cout, cout))

    def forward(self, x: SparseTensor, skip: SparseTensor) -> SparseTensor:
        y = self.up(x)
        return self.blocks(y.with_feats(torch.cat([y.feats, skip.feats], dim=1)))


def widths(width: float) -> list[int]:
    """CHANNELS scaled by ``width`` (at least 1 each)."""
    return [max(1, round(c * width)) for c in CHANNELS]


class MinkUNet(nn.Module):
    """Stem + 4 down stages + 4 up stages of residual blocks, and a linear classifier."""

    def __init__(self, in_channels: int, num_classes: int, width: float = 1.0) -> None:
        super().__init__()
        cs = widths(width)
        self.stem = nn.Sequential(_conv_bn_relu(in_channels, cs[0]), _conv_bn_relu(cs[0], cs[0]))
        self.down = nn.ModuleList(_Down(cs[i], cs[i + 1]) for i in range(4))
        skips = [cs[3], cs[2], cs[1], cs[0]]
        self.up = nn.ModuleList(_Up(cs[4 + i], skips[i], cs[5 + i]) for i in range(4))
        self.classifier = nn.Linear(cs[8], num_classes)

    def forward(self, batch: VoxelInput) -> torch.Tensor:
        x = self.stem(SparseTensor(batch.coords, batch.feats))
        encoded = [x]
        for stage in self.down:
            encoded.append(stage(encoded[-1]))
        y = encoded[-1]
        for stage, skip in zip(self.up, reversed(encoded[:-1])):
            y = stage(y, skip)
        return self.classifier(y.feats).index_select(0, batch.inverse)


def _point_mlp(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, cout), nn.BatchNorm1d(cout), nn.ReLU(True))


class SPVCNN(MinkUNet):
    """MinkUNet with a point branch, as the official SPVCNN: each point takes its voxel's
    features; after the encoder and after the second and fourth up stages the point features
    are the voxel's plus an MLP of the previous ones, and (the first two times) they *replace*
    the voxel features by their mean per voxel (the official configs set its dropout to 0).
    The classifier reads the three point features concatenated (480 channels at width 1.0)."""

    def __init__(self, in_channels: int, num_classes: int, width: float = 1.0) -> None:
        super().__init__(in_channels, num_classes, width)
        cs = widths(width)
        self.point = nn.ModuleList([_point_mlp(cs[0], cs[4]), _point_mlp(cs[4], cs[6]),
                                    _point_mlp(cs[6], cs[8])])
        self.classifier = nn.Linear(cs[4] + cs[6] + cs[8], num_classes)

    @staticmethod
    def _point_voxels(x: SparseTensor, inverse: torch.Tensor) -> torch.Tensor:
        """Each point's voxel at the stride of ``x`` (following the parents up from stride 1)."""
        index, stride = inverse, 1
        while stride < x.stride:
            index = x.maps.downsample[stride].parent[index]
            stride *= 2
        return index

    def _to_voxels(self, x: SparseTensor, point_feats: torch.Tensor,
                   index: torch.Tensor) -> SparseTensor:
        """``x`` with its features replaced by the mean of its points' features."""
        sums = point_feats.new_zeros(len(x.feats), point_feats.shape[1]).index_add_(
            0, index, point_feats)
        counts = torch.bincount(index, minlength=len(x.feats)).clamp_(min=1)
        return x.with_feats(sums / counts[:, None].to(sums.dtype))

    def forward(self, batch: VoxelInput) -> torch.Tensor:
        x = self.stem(SparseTensor(batch.coords, batch.feats))
        z = [x.feats.index_select(0, batch.inverse)]  # point features from the stem's voxels
        encoded = [x]
        for stage in self.down:
            encoded.append(stage(encoded[-1]))
        y = encoded[-1]
        for i, (stage, skip) in enumerate(zip([None, *self.up], reversed(encoded))):
            if stage is not None:
                y = stage(y, skip)
            if i in (0, 2, 4):  # after the encoder, the 2nd and the 4th up stage
                index = self._point_voxels(y, batch.inverse)
                z.append(y.feats.index_select(0, index) + self.point[i // 2](z[-1]))
                if i < 4:
                    y = self._to_voxels(y, z[-1], index)
        return self.classifier(torch.cat(z[1:], dim=1))
