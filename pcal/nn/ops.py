"""Sparse convolution layers: gather -> matmul per kernel offset -> one summing product.

``SubmanifoldConv3d`` keeps the voxel set (output voxel i sums its neighbours), ``DownConv3d``
(kernel 2, stride 2) folds each 2 x 2 x 2 cell into one coarse voxel, and ``UpConv3d`` (the
transposed convolution) brings features back to the finer voxels that the matching
``DownConv3d`` started from.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from pcal.nn import kernels
from pcal.nn.sparse import OffsetPairs, PairPlan, SparseTensor


def _weight(offsets: int, cin: int, cout: int) -> nn.Parameter:
    """A (offsets, cin, cout) weight, initialised as torch initialises Conv3d."""
    bound = 1.0 / math.sqrt(cin * offsets)
    return nn.Parameter(torch.empty(offsets, cin, cout).uniform_(-bound, bound))


class _PairConv(torch.autograd.Function):
    """out = base + sum over offsets k of scatter(outputs_k, feats[inputs_k] @ weight[k]).

    Per offset, a gather of its pairs' features and at once (while they are in cache) their
    matmul into a shared products buffer; then one sum into the outputs (a product with the
    plan's summing matrix). The backward is the same steps transposed, offset by offset,
    gathering the features again rather than keeping them (faster, and no (P, C) copy held per
    layer). Written as an autograd Function to avoid autograd's per-offset copies; the tests
    hold it against dense ``conv3d``. The pure-torch path: the fallback, the GPU's path and
    the compiled kernel's reference.
    """

    @staticmethod
    def forward(ctx, feats, weight, base, plan: PairPlan):
        w = weight.to(feats.dtype)  # under autocast, features may be of lower precision
        products = feats.new_empty(len(plan.inputs), weight.shape[2])
        for k, (lo, hi) in zip(plan.offsets, plan.bounds):
            torch.mm(F.embedding(plan.inputs[lo:hi], feats), w[k], out=products[lo:hi])
        ctx.save_for_backward(feats, w)
        ctx.plan, ctx.weight_dtype = plan, weight.dtype
        return _sum_into(plan.to_outputs, products, base.dtype, base)

    @staticmethod
    def backward(ctx, grad_out):
        feats, w = ctx.saved_tensors
        plan = ctx.plan
        grad_out = grad_out.contiguous()
        grad_weight = torch.zeros_like(w)
        wanted = ctx.needs_input_grad[0]  # not for the first layer's input points
        grad_gathered = feats.new_empty(len(plan.inputs) if wanted else 0, feats.shape[1])
        for k, (lo, hi) in zip(plan.offsets, plan.bounds):
            grad_products = F.embedding(plan.outputs[lo:hi], grad_out).to(feats.dtype)
            torch.mm(F.embedding(plan.inputs[lo:hi], feats).T, grad_products,
                     out=grad_weight[k])
            if wanted:
                torch.mm(grad_products, w[k].T, out=grad_gathered[lo:hi])
        grad_feats = _sum_into(plan.to_inputs, grad_gathered, feats.dtype) if wanted else None
        return grad_feats, grad_weight.to(ctx.weight_dtype), grad_out, None


class _CompiledPairConv(torch.autograd.Function):
    """out = sum over the plan's pairs of feats[input] @ weight[offset] into their outputs,
    by the compiled kernel (:mod:`pcal.nn.kernels`): the forward over tiles of output voxels,
    the input gradient the same sum over tiles of input voxels with the transposed weights,
    the weight gradient per offset."""

    @staticmethod
    def forward(ctx, feats, weight, plan: PairPlan):
        ctx.save_for_backward(feats, weight)
        ctx.plan = plan
        tile = _tile_rows(weight.shape[2])
        return kernels.neighbour_sum(feats, weight, plan.tiles(True, tile), plan.segments[3],
                                     tile, plan.n_out)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        plan = ctx.plan
        grad_out = grad_out.contiguous()
        grad_feats = None
        if ctx.needs_input_grad[0]:  # not for the first layer's input points
            tile = _tile_rows(weight.shape[1])
            grad_feats = kernels.neighbour_sum(grad_out, weight.transpose(1, 2).contiguous(),
                                               plan.tiles(False, tile), plan.segments[3],
                                               tile, plan.n_in)
        grad_weight = kernels.neighbour_weight_grad(feats, grad_out, plan.segments,
                                                    len(weight))
        return grad_feats, grad_weight, None


def _tile_rows(channels: int) -> int:
    """The compiled kernel's rows a tile for sums of ``channels`` wide: a power of two, up to
    64 KB of them (a tile's rows stay in the L2 cache while its offsets' weights pass over
    them; layers of close widths share one tiling of a plan's pairs)."""
    return 1 << max(4, (16384 // channels).bit_length() - 1)


def _compiled(feats: torch.Tensor) -> bool:
    """Whether the compiled kernel takes this convolution: float32 on the CPU, no autocast,
    the kernel loaded."""
    return (feats.device.type == "cpu" and feats.dtype == torch.float32
            and not torch.is_autocast_enabled("cpu") and kernels.active())


def _sum_into(matrix: torch.Tensor, values: torch.Tensor, dtype: torch.dtype,
              base: torch.Tensor | None = None) -> torch.Tensor:
    """``base + matrix @ values`` (or ``matrix @ values``) in ``dtype``; the summing matrix
    holds float32 ones, and the sum of half-precision values is taken in float32 (torch's CSR
    product has no bfloat16 kernel on the CPU)."""
    wide = dtype if dtype in (torch.float32, torch.float64) else torch.float32
    if wide != matrix.dtype:
        matrix = matrix.to(wide)
    values = values.to(wide)
    with torch.autocast(values.device.type, enabled=False):  # else addmm is cast back down
        out = (torch.sparse.mm(matrix, values) if base is None else
               torch.addmm(base.to(wide), matrix, values))
    return out.to(dtype)


def _convolve(feats: torch.Tensor, weight: torch.Tensor, pairs: OffsetPairs, n_out: int,
              centre: int | None = None) -> torch.Tensor:
    """(n_out, Co): out[outputs_k] += feats[inputs_k] @ weight[k] over every offset k.
    ``centre`` is the offset that pairs each voxel with itself (a submanifold convolution's),
    which the pure-torch path takes as one matmul."""
    if _compiled(feats):
        plan = pairs.plan(None, len(feats), n_out)
        if plan.offsets:
            return _CompiledPairConv.apply(feats, weight, plan)
        return feats.new_zeros(n_out, weight.shape[2])
    base = (feats.new_zeros(n_out, weight.shape[2]) if centre is None
            else feats @ weight[centre])  # the centre pairs each voxel with itself
    plan = pairs.plan(centre, len(feats), n_out)
    if not plan.offsets:
        return base
    return _PairConv.apply(feats, weight, base, plan)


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
        out = _convolve(x.feats, self.weight, x.submanifold_pairs(self.kernel), len(x.feats),
                        centre=self.kernel**3 // 2)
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
        out = _convolve(x.feats, self.weight, down.pairs, len(down.coarse_coords))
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
        down = x.maps.downsample[fine]
        if _compiled(x.feats):  # the down-sampling's pairs, each fine voxel's one sum
            out = _convolve(x.feats, self.weight, down.transposed, len(down.parent))
        else:  # each fine voxel has exactly one parent: a gather and a reorder
            parts = [x.feats.index_select(0, parents) @ self.weight[k]
                     for k, parents in enumerate(down.pairs.outputs)]
            order = torch.cat(down.pairs.inputs)
            out = torch.cat(parts).index_select(0, torch.argsort(order))
        return SparseTensor(x.maps.coords[fine], out, fine, x.maps)


class _CompiledBatchNorm(torch.autograd.Function):
    """A batch norm in training over the rows of (N, C) features, and the ReLU after it
    where asked, by the compiled kernel."""

    @staticmethod
    def forward(ctx, feats, weight, bias, eps: float, relu: bool):
        out, mean, invstd, var = kernels.batch_norm_forward(feats, weight, bias, eps, relu)
        ctx.save_for_backward(feats, mean, invstd, weight, out if relu else None)
        ctx.mark_non_differentiable(mean, var)
        return out, mean, var

    @staticmethod
    def backward(ctx, grad_out, _grad_mean, _grad_var):
        grad_feats, grad_weight, grad_bias = kernels.batch_norm_backward(
            grad_out.contiguous(), *ctx.saved_tensors)
        return grad_feats, grad_weight, grad_bias, None, None


class BatchNorm(nn.BatchNorm1d):
    """BatchNorm over the voxels' features, and a ReLU after it where ``relu``; in training,
    by the compiled kernel where it takes them (the running statistics updated as torch
    updates them)."""

    def forward(self, x: SparseTensor, relu: bool = False) -> SparseTensor:  # type: ignore[override]
        feats = x.feats
        if not (self.training and self.affine and self.track_running_stats
                and len(feats) > 1 and _compiled(feats)):
            out = super().forward(feats)
            return x.with_feats(torch.relu_(out) if relu else out)
        out, mean, var = _CompiledBatchNorm.apply(feats, self.weight, self.bias, self.eps, relu)
        with torch.no_grad():
            self.num_batches_tracked.add_(1)
            factor = (1 / float(self.num_batches_tracked) if self.momentum is None
                      else self.momentum)
            self.running_mean.lerp_(mean, factor)
            self.running_var.lerp_(var * (len(feats) / (len(feats) - 1)), factor)
        return x.with_feats(out)


class ReLU(nn.ReLU):
    """ReLU on the voxels' features."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.with_feats(super().forward(x.feats))


class Sequential(nn.Sequential):
    """``nn.Sequential`` over sparse tensors that takes a :class:`BatchNorm` and the
    :class:`ReLU` after it in one step (the compiled kernel's fused pass; the modules, and so
    a checkpoint's keys, as unfused)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        layers = list(self)
        i = 0
        while i < len(layers):
            fused = (isinstance(layers[i], BatchNorm) and i + 1 < len(layers)
                     and isinstance(layers[i + 1], ReLU))
            x = layers[i](x, relu=True) if fused else layers[i](x)
            i += 2 if fused else 1
        return x
