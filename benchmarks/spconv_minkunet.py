"""pcal's MinkUNet layout built in spconv 2.x (the peer library the step benchmark compares
against; installed by the optional ``bench`` extra, never a dependency of pcal).

Same channels, blocks and strides as :class:`pcal.nn.models.MinkUNet`: submanifold 3x3x3
convolutions with one indice key per stride, ``SparseConv3d`` (kernel 2, stride 2) down and
``SparseInverseConv3d`` back up on the same key, batch norm and ReLU on the features.
"""

from __future__ import annotations

import torch
from torch import nn

from pcal.nn.models import widths


def available() -> str | None:
    """None where spconv can be used, else why not."""
    try:
        import spconv.pytorch  # noqa: F401
    except ImportError as e:
        return f"spconv is not installed ({e}); pip install -e '.[bench]'"
    return None


def patch_cpu_backward() -> None:
    """spconv's CPU backward asks for a CUDA stream; on a CPU-only torch it has none (0)."""
    import spconv.pytorch.ops as ops

    ops.get_current_stream = lambda: 0


def build(in_channels: int, num_classes: int, width: float) -> nn.Module:
    """The spconv MinkUNet at ``width``."""
    import spconv.pytorch as spconv

    def norm(x, bn):
        return x.replace_feature(bn(x.features))

    class Block(nn.Module):
        def __init__(self, cin: int, cout: int, key: str) -> None:
            super().__init__()
            self.conv1 = spconv.SubMConv3d(cin, cout, 3, bias=False, indice_key=key)
            self.bn1 = nn.BatchNorm1d(cout)
            self.conv2 = spconv.SubMConv3d(cout, cout, 3, bias=False, indice_key=key)
            self.bn2 = nn.BatchNorm1d(cout)
            self.short = (None if cin == cout else
                          spconv.SubMConv3d(cin, cout, 1, bias=False, indice_key=key + "c1"))
            self.bn_short = None if cin == cout else nn.BatchNorm1d(cout)

        def forward(self, x):
            y = norm(self.conv1(x), self.bn1)
            y = y.replace_feature(torch.relu(y.features))
            y = norm(self.conv2(y), self.bn2)
            s = x if self.short is None else norm(self.short(x), self.bn_short)
            return y.replace_feature(torch.relu(y.features + s.features))

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            cs = widths(width)
            self.stem = nn.ModuleList([spconv.SubMConv3d(in_channels, cs[0], 3, bias=False,
                                                         indice_key="s1"),
                                       spconv.SubMConv3d(cs[0], cs[0], 3, bias=False,
                                                         indice_key="s1")])
            self.stem_bn = nn.ModuleList([nn.BatchNorm1d(cs[0]), nn.BatchNorm1d(cs[0])])
            self.down = nn.ModuleList()
            self.down_bn = nn.ModuleList()
            self.down_blocks = nn.ModuleList()
            for i in range(4):
                self.down.append(spconv.SparseConv3d(cs[i], cs[i], 2, stride=2, bias=False,
                                                     indice_key=f"d{i}"))
                self.down_bn.append(nn.BatchNorm1d(cs[i]))
                key = f"s{2 ** (i + 1)}"
                self.down_blocks.append(nn.Sequential(Block(cs[i], cs[i + 1], key),
                                                      Block(cs[i + 1], cs[i + 1], key)))
            skips = [cs[3], cs[2], cs[1], cs[0]]
            self.up = nn.ModuleList()
            self.up_bn = nn.ModuleList()
            self.up_blocks = nn.ModuleList()
            for i in range(4):
                self.up.append(spconv.SparseInverseConv3d(cs[4 + i], cs[5 + i], 2, bias=False,
                                                          indice_key=f"d{3 - i}"))
                self.up_bn.append(nn.BatchNorm1d(cs[5 + i]))
                key = f"s{2 ** (3 - i)}"
                self.up_blocks.append(nn.Sequential(Block(cs[5 + i] + skips[i], cs[5 + i], key),
                                                    Block(cs[5 + i], cs[5 + i], key)))
            self.classifier = nn.Linear(cs[8], num_classes)

        def forward(self, x, inverse):
            for conv, bn in zip(self.stem, self.stem_bn):
                x = norm(conv(x), bn)
                x = x.replace_feature(torch.relu(x.features))
            encoded = [x]
            for conv, bn, blocks in zip(self.down, self.down_bn, self.down_blocks):
                y = norm(conv(encoded[-1]), bn)
                encoded.append(blocks(y.replace_feature(torch.relu(y.features))))
            y = encoded[-1]
            for conv, bn, blocks, skip in zip(self.up, self.up_bn, self.up_blocks,
                                              reversed(encoded[:-1])):
                y = norm(conv(y), bn)
                y = y.replace_feature(torch.cat([torch.relu(y.features), skip.features], 1))
                y = blocks(y)
            return self.classifier(y.features)[inverse]

    return Net()


def sparse_input(coords: torch.Tensor, feats: torch.Tensor):
    """A ``SparseConvTensor`` of pcal's (V, 4) batch + x, y, z coordinates."""
    import spconv.pytorch as spconv

    xyz = coords[:, 1:] - coords[:, 1:].min(0).values
    indices = torch.cat([coords[:, :1], xyz], 1).int().contiguous()
    shape = (-(-(xyz.max(0).values + 1) // 16) * 16).tolist()  # 4 halvings stay whole
    return spconv.SparseConvTensor(feats, indices, shape, int(coords[:, 0].max()) + 1)
