"""SalsaNext (Cortinhal et al., 2020) on a spherical range image of each scan.

A scan's points are projected to a ``rows x cols`` image (rows: elevation bins between the
sensor's ``fov_up`` and ``fov_down``; columns: azimuth, straight ahead in the middle); a pixel
takes the nearest of its points, and its channels are that point's range, x, y, z and
intensity (standardised) and a validity mask. The network's logits go back to every point
through its pixel, including the points a nearer one hid. Points above or below the vertical
field of view go to the top or bottom row. With ``range_knn``, evaluation refines them as
SalsaNext does (RangeNet++'s k-nearest-neighbour post-processing, :func:`knn_log_probabilities`):
each point takes the mean probabilities of the pixels of its window nearest to it in range, so a
point hidden behind a nearer one is labelled by the surface it lies on.

The architecture is the authors' (a context module of three residual blocks, five dilated
residual blocks with average pooling and 2D dropout, four pixel-shuffle decoder blocks);
``width`` scales its channels as it scales MinkUNet's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from pcal.nn.models import VoxelInput, first_in_groups

#: The image's channels: range, x, y, z, intensity, validity.
CHANNELS = 6
#: Mean and spread of range, x, y, z, intensity (SalsaNext's SemanticKITTI statistics).
MEANS = (12.12, 10.88, 0.23, -1.04, 0.21)
STDS = (12.32, 11.47, 6.91, 0.86, 0.16)
#: Each side of the image is padded to a multiple of this (four poolings by two).
STRIDE = 16
#: Channels of the context module and the residual blocks 1-5 at width 1.0.
WIDTHS = (32, 64, 128, 256, 256, 256)
DROPOUT = 0.2
#: The k-nearest-neighbour post-processing (RangeNet++'s defaults): neighbours, window side,
#: the Gaussian's sigma (pixels) and the range cutoff (metres).
KNN = (5, 5, 1.0, 1.0)


@dataclass(frozen=True)
class RangeProjection:
    """The range image: ``rows`` x ``cols`` pixels, elevations from ``fov_up`` to
    ``fov_down`` degrees."""

    rows: int = 64
    cols: int = 1024
    fov_up: float = 3.0
    fov_down: float = -25.0

    def pixels(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(row, col) int64 of each point of ``xyz`` (P, 3), inside the image."""
        depth = xyz.norm(dim=1).clamp_min(1e-6)
        yaw = -torch.atan2(xyz[:, 1], xyz[:, 0])
        pitch = torch.asin((xyz[:, 2] / depth).clamp(-1, 1))
        up, down = math.radians(self.fov_up), math.radians(self.fov_down)
        col = (0.5 * (yaw / math.pi + 1) * self.cols).floor().clamp(0, self.cols - 1)
        row = ((up - pitch) / (up - down) * self.rows).floor().clamp(0, self.rows - 1)
        return row.long(), col.long()

    def images(self, point_feats: torch.Tensor, scan: torch.Tensor, scans: int
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """The (scans, 6, rows, cols) images of points (P, 4: x, y, z, intensity) of scans
        ``scan`` (P,), and each point's pixel as a flat index into scans x rows x cols."""
        xyz = point_feats[:, :3]
        row, col = self.pixels(xyz)
        pixel = (scan * self.rows + row) * self.cols + col
        depth = xyz.norm(dim=1)
        nearest = first_in_groups(pixel, 1, torch.argsort(depth, stable=True))  # ties: first
        values = torch.cat([depth[:, None], point_feats[:, :4]], dim=1)
        values = (values - values.new_tensor(MEANS)) / values.new_tensor(STDS)
        values = torch.cat([values, values.new_ones(len(values), 1)], dim=1)
        image = values.new_zeros(scans * self.rows * self.cols, CHANNELS)
        image = image.index_copy(0, pixel[nearest], values[nearest])
        image = image.view(scans, self.rows, self.cols, CHANNELS).permute(0, 3, 1, 2)
        return image.contiguous(), pixel


def knn_log_probabilities(logits: torch.Tensor, ranges: torch.Tensor, pixel: torch.Tensor,
                          depth: torch.Tensor) -> torch.Tensor:
    """(P, C) log of each point's mean class probabilities over the :data:`KNN` pixels of its
    window nearest to it in range (``logits`` (B, C, H, W), the pixels' ``ranges`` (B, H, W),
    0 where empty; each point's flat ``pixel`` and ``depth``). As RangeNet++: a neighbour's
    distance is its range difference times one minus a Gaussian of its offset, the point's own
    pixel counts at distance 0, neighbours past the cutoff do not count; the mean of the
    probabilities replaces the original's vote, so that the output stays a distribution for
    scoring."""
    k, window, sigma, cutoff = KNN
    classes, rows, cols = logits.shape[1:]
    half = window // 2
    dy, dx = (d.flatten() for d in torch.meshgrid(
        torch.arange(-half, half + 1, device=pixel.device),
        torch.arange(-half, half + 1, device=pixel.device), indexing="ij"))
    row, col = (pixel // cols) % rows, pixel % cols
    r, c = row[:, None] + dy, col[:, None] + dx
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    flat = ((pixel // (rows * cols))[:, None] * rows + r.clamp(0, rows - 1)) * cols + \
        c.clamp(0, cols - 1)
    neighbour = ranges.reshape(-1)[flat]
    offset_weight = 1 - torch.exp(-(dy ** 2 + dx ** 2).to(depth.dtype) / (2 * sigma ** 2))
    distance = (neighbour - depth[:, None]).abs() * offset_weight
    counts = inside & (neighbour > 0) & (distance <= cutoff)
    counts[:, dy.numel() // 2] = True  # the point's own pixel
    distance = torch.where(counts, distance, torch.inf)
    distance[:, dy.numel() // 2] = 0
    nearest = distance.topk(min(k, dy.numel()), dim=1, largest=False).indices
    chosen = counts.gather(1, nearest).to(logits.dtype)
    probabilities = logits.permute(0, 2, 3, 1).reshape(-1, classes).softmax(dim=1)
    mean = (probabilities[flat.gather(1, nearest)] * chosen[..., None]).sum(dim=1)
    return (mean / chosen.sum(dim=1, keepdim=True)).clamp_min(1e-12).log()


def _conv(cin: int, cout: int, kernel: int, dilation: int = 1) -> nn.Sequential:
    """Convolution, LeakyReLU, batch norm: SalsaNext's unit (the activation before the
    norm)."""
    padding = dilation * (kernel - 1) // 2 if kernel % 2 else 1
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, padding=padding, dilation=dilation),
                         nn.LeakyReLU(), nn.BatchNorm2d(cout))


class ContextBlock(nn.Module):
    """1x1 convolution, then a 3x3 and a dilated 3x3 added back to it."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1), nn.LeakyReLU())
        self.main = nn.Sequential(_conv(cout, cout, 3), _conv(cout, cout, 3, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = self.shortcut(x)
        return shortcut + self.main(shortcut)


class DilatedStack(nn.Module):
    """A 3x3, a dilated 3x3 and a dilated 2x2 convolution in a row, their three outputs
    joined by a 1x1: the body of SalsaNext's encoder and decoder blocks."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.convs = nn.ModuleList([_conv(cin, cout, 3), _conv(cout, cout, 3, 2),
                                    _conv(cout, cout, 2, 2)])
        self.join = _conv(3 * cout, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outputs = []
        for conv in self.convs:
            x = conv(x)
            outputs.append(x)
        return self.join(torch.cat(outputs, dim=1))


class EncoderBlock(nn.Module):
    """A residual dilated stack, then dropout and (``pool``) 3x3 average pooling by two;
    returns (the block's output, the features before pooling for the skip)."""

    def __init__(self, cin: int, cout: int, dropout: bool = True, pool: bool = True) -> None:
        super().__init__()
        self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1), nn.LeakyReLU())
        self.body = DilatedStack(cin, cout)
        self.dropout = nn.Dropout2d(DROPOUT) if dropout else nn.Identity()
        self.pool = nn.AvgPool2d(3, stride=2, padding=1) if pool else nn.Identity()

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.shortcut(x) + self.body(x)
        return self.pool(self.dropout(features)), features


class DecoderBlock(nn.Module):
    """Pixel shuffle by two, joined with the encoder's skip, then a dilated stack; dropout
    throughout (``dropout``)."""

    def __init__(self, cin: int, cskip: int, cout: int, dropout: bool = True) -> None:
        super().__init__()
        self.shuffle = nn.PixelShuffle(2)
        self.body = DilatedStack(cin // 4 + cskip, cout)
        self.dropout = nn.Dropout2d(DROPOUT) if dropout else nn.Identity()

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        up = self.dropout(self.shuffle(x))
        return self.dropout(self.body(self.dropout(torch.cat([up, skip], dim=1))))


def widths(width: float) -> list[int]:
    """Channels at ``width``, multiples of 4 (the pixel shuffle's)."""
    return [max(4, round(c * width / 4) * 4) for c in WIDTHS]


class SalsaNext(nn.Module):
    """SalsaNext on each scan's range image (:class:`RangeProjection`); C logits per point."""

    def __init__(self, in_channels: int, num_classes: int, width: float = 1.0,
                 range_rows: int = RangeProjection.rows,
                 range_cols: int = RangeProjection.cols,
                 fov_up: float = RangeProjection.fov_up,
                 fov_down: float = RangeProjection.fov_down, range_knn: bool = False) -> None:
        super().__init__()
        if in_channels != 4:
            raise ValueError("SalsaNext takes points of x, y, z, intensity")
        self.projection = RangeProjection(range_rows, range_cols, fov_up, fov_down)
        self.knn = range_knn
        c = widths(width)
        self.context = nn.Sequential(ContextBlock(CHANNELS, c[0]), ContextBlock(c[0], c[0]),
                                     ContextBlock(c[0], c[0]))
        self.encoder = nn.ModuleList([
            EncoderBlock(c[0], c[1], dropout=False), EncoderBlock(c[1], c[2]),
            EncoderBlock(c[2], c[3]), EncoderBlock(c[3], c[4]),
            EncoderBlock(c[4], c[5], pool=False)])
        self.decoder = nn.ModuleList([
            DecoderBlock(c[5], c[4], c[2]), DecoderBlock(c[2], c[3], c[2]),
            DecoderBlock(c[2], c[2], c[1]), DecoderBlock(c[1], c[1], c[0], dropout=False)])
        self.classifier = nn.Conv2d(c[0], num_classes, 1)

    def forward(self, batch: VoxelInput) -> torch.Tensor:
        scan, scans = batch.point_scans()
        image, pixel = self.projection.images(batch.point_feats, scan, scans)
        logits = self.classifier(self._unet(image))
        if self.knn and not self.training:
            ranges = (image[:, 0] * STDS[0] + MEANS[0]) * image[:, CHANNELS - 1]
            return knn_log_probabilities(logits, ranges, pixel,
                                         batch.point_feats[:, :3].norm(dim=1))
        return logits.permute(0, 2, 3, 1).reshape(-1, logits.shape[1]).index_select(0, pixel)

    def _unet(self, image: torch.Tensor) -> torch.Tensor:
        """The network on images padded to a multiple of :data:`STRIDE`, cropped back."""
        rows, cols = image.shape[2:]
        padded = F.pad(image, (0, -cols % STRIDE, 0, -rows % STRIDE))
        x = self.context(padded)
        skips = []
        for block in self.encoder:
            x, skip = block(x)
            skips.append(skip)
        for block, skip in zip(self.decoder, reversed(skips[:-1])):
            x = block(x, skip)
        return x[:, :, :rows, :cols]
