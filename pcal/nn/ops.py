"""Sparse convolution layers: gather -> matmul -> index_add per kernel offset, autograd by torch.

``SubmanifoldConv3d`` keeps the voxel set (output voxel i sums its neighbours), ``DownConv3d``
(kernel 2, stride 2) folds each 2 x 2 x 2 cell into one coarse voxel, and ``UpConv3d`` (the
transposed convolution) brings features back to the finer voxels that the matching
``DownConv3d`` started from.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

from pcal.nn.sparse import OffsetPairs, SparseTensor


def _weight(offsets: int, cin: int, cout: int) -> nn.Parameter:
    """A (offsets, cin, cout) weight, initialised as torch initialises Conv3d."""
    bound = 1.0 / math.sqrt(cin * offsets)
    return nn.Parameter(torch.empty(offsets, cin, cout).uniform_(-bound, bound))


class _PairConv(torch.autograd.Function):
    """out = centre + sum over offsets k of scatter(outputs_k, feats[inputs_k] @ weight[k]).

    One gather of all pairs, one matmul per offset into a shared buffer, one ``index_add``; the
    backward is the same three steps transposed. Written as an autograd Function (in torch, no
    compiled code) only to avoid autograd's per-offset copies; the tests hold its gradients
    against dense ``conv3d``.
    """

    @staticmethod
    def forward(ctx, feats, weight, base, inputs, outputs, sizes, offsets):
        gathered = feats.index_select(0, inputs)
        w = weight.to(feats.dtype)  # under autocast, features may be of lower precision
        products = feats.new_empty(len(inputs), weight.shape[2])
        for k, (lo, hi) in zip(offsets, _bounds(sizes)):
            torch.mm(gathered[lo:hi], w[k], out=products[lo:hi])
        ctx.save_for_backward(gathered, w, inputs, outputs)
        ctx.meta = (sizes, offsets, len(feats), weight.dtype)
        return base.index_add(0, outputs, products.to(base.dtype))

    @staticmethod
    def backward(ctx, grad_out):
        gathered, w, inputs, outputs = ctx.saved_tensors
        sizes, offsets, n_in, weight_dtype = ctx.meta
        grad_products = grad_out.index_select(0, outputs).to(gathered.dtype)
        grad_weight = torch.zeros_like(w)
        grad_gathered = torch.empty_like(gathered)
        for k, (lo, hi) in zip(offsets, _bounds(sizes)):
            torch.mm(gathered[lo:hi].T, grad_products[lo:hi], out=grad_weight[k])
            torch.mm(grad_products[lo:hi], w[k].T, out=grad_gathered[lo:hi])
        grad_feats = gathered.new_zeros(n_in, gathered.shape[1]).index_add_(0, inputs,
                                                                           grad_gathered)
        return grad_feats, grad_weight.to(weight_dtype), grad_out, None, None, None, None


def _bounds(sizes: list[int]) -> list[tuple[int, int]]:
    ends = list(itertools.accumulate(sizes))
    return list(zip([0, *ends[:-1]], ends))


def _gather_matmul_scatter(feats: torch.Tensor, weight: torch.Tensor, pairs: OffsetPairs,
                           base: torch.Tensor, skip: int | None = None) -> torch.Tensor:
    """``base`` + sum over offsets k of out[outputs_k] += feats[inputs_k] @ weight[k]."""
    offsets = [k for k, i in enumerate(pairs.inputs) if k != skip and len(i)]
    if not offsets:
        return base
    inputs = torch.cat([pairs.inputs[k] for k in offsets])
    outputs = torch.cat([pairs.outputs[k] for k in offsets])
    sizes = [len(pairs.inputs[k]) for k in offsets]
    return _PairConv.apply(feats, weight, base, inputs, outputs, sizes, offsets)


class SubmanifoldConv3d(nn.Module):
    """A 3D convolution (odd ``kernel``) evaluated only at the input's voxels."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, bias: bool = False) -> None:
        super().__init__()
        if kernel % 2 == 0:
            raise ValueError(f"submanifold kernels are odd, got {kernel}")
        self.kernel = kernel
        self.weight = _weight(kernel**3, cin, cout)
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None

    def forward(self, x: SparseTensor) -> SparseTensor:
        pairs = x.submanifold_pairs(self.kernel)
        center = self.kernel**3 // 2
        out = x.feats @ self.weight[center]  # the centre offset pairs each voxel with itself
        out = _gather_matmul_scatter(x.feats, self.weight, pairs, out, skip=center)
        if self.bias is not None:
            out = out + self.bias
        return x.with_feats(out)


class DownConv3d(nn.Module):
    """A convolution with kernel 2 and stride 2: each 2 x 2 x 2 cell becomes one voxel."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.weight = _weight(8, cin, cout)

    def forward(self, x: SparseTensor) -> SparseTensor:
        down = x.downsample()
        base = x.feats.new_zeros(len(down.coarse_coords), self.weight.shape[2])
        out = _gather_matmul_scatter(x.feats, self.weight, down.pairs, base)
        return SparseTensor(down.coarse_coords, out, x.stride * 2, x.maps)


class UpConv3d(nn.Module):
    """The transposed convolution (kernel 2, stride 2) back to the voxels of half the stride."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.weight = _weight(8, cin, cout)

    def forward(self, x: SparseTensor) -> SparseTensor:
        fine = x.stride // 2
        if fine < 1 or fine not in x.maps.downsample:
            raise ValueError(f"no finer voxels to go back to from stride {x.stride}")
        pairs = x.maps.downsample[fine].pairs
        # each fine voxel has exactly one parent: no sums, only a gather and a reorder
        parts = [x.feats.index_select(0, parents) @ self.weight[k]
                 for k, parents in enumerate(pairs.outputs)]
        order = torch.cat(pairs.inputs)
        out = torch.cat(parts).index_select(0, torch.argsort(order))
        return SparseTensor(x.maps.coords[fine], out, fine, x.maps)


class BatchNorm(nn.BatchNorm1d):
    """BatchNorm over the voxels' features."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.with_feats(super().forward(x.feats))


class ReLU(nn.ReLU):
    """ReLU on the voxels' features."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.with_feats(super().forward(x.feats))
