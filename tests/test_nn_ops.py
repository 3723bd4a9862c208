"""Sparse convolutions against torch's dense conv3d / conv_transpose3d (values and gradients)."""

import contextlib

import pytest
import torch
import torch.nn.functional as F

from pcal.nn.ops import DownConv3d, SubmanifoldConv3d, UpConv3d
from pcal.nn.sparse import SparseTensor, pack, unpack

TOL = dict(atol=1e-5, rtol=1e-5)
#: Widths and precisions: float64 runs the pure-torch path; float32 the compiled kernel where it
#: is built (its vector paths: 16 and 24 outputs), else the torch path in float32.
PRECISIONS = [(torch.float64, 4, 5, TOL), (torch.float32, 8, 16, dict(atol=1e-4, rtol=1e-4)),
              (torch.float32, 3, 24, dict(atol=1e-4, rtol=1e-4))]


def random_voxels(batch: int, grid: int, density: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    cells = torch.rand(batch, grid, grid, grid, generator=g) < density
    return torch.nonzero(cells).to(torch.int64)  # (N, 4): batch, x, y, z


def densify(coords, feats, batch, grid):
    dense = feats.new_zeros(batch, feats.shape[1], grid, grid, grid)
    dense[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    return dense


def at(dense, coords, scale=1):
    c = torch.div(coords[:, 1:], scale, rounding_mode="floor")
    return dense[coords[:, 0], :, c[:, 0], c[:, 1], c[:, 2]]


def dense_weight(weight, kernel):
    """(k^3, cin, cout) -> conv3d's (cout, cin, k, k, k)."""
    return weight.permute(2, 1, 0).reshape(weight.shape[2], weight.shape[1], kernel, kernel,
                                           kernel)


def test_pack_round_trip():
    coords = torch.tensor([[0, -5, 7, 0], [3, 100, -100, 2]])
    assert torch.equal(unpack(pack(coords)), coords)


@pytest.mark.parametrize("kernel", [1, 3, 5])
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("dtype, cin, cout, tol", PRECISIONS)
def test_submanifold_equals_dense_conv(kernel, batch, dtype, cin, cout, tol):
    grid = 7
    coords = random_voxels(batch, grid, 0.25, seed=kernel + batch)
    feats = torch.randn(len(coords), cin, dtype=dtype, requires_grad=True)
    conv = SubmanifoldConv3d(cin, cout, kernel).to(dtype)
    out = conv(SparseTensor(coords, feats)).feats
    weight = dense_weight(conv.weight, kernel).detach().requires_grad_()
    dense_in = densify(coords, feats, batch, grid)
    expected = at(F.conv3d(dense_in, weight, padding=kernel // 2), coords)
    assert torch.allclose(out, expected, **tol)
    r = torch.randn_like(out)
    (grad_f, grad_w) = torch.autograd.grad((out * r).sum(), (feats, conv.weight))
    (grad_fd, grad_wd) = torch.autograd.grad((expected * r).sum(), (feats, weight))
    assert torch.allclose(grad_f, grad_fd, **tol)
    assert torch.allclose(dense_weight(grad_w, kernel), grad_wd, **tol)


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("dtype, cin, cout, tol", PRECISIONS)
def test_down_conv_equals_strided_dense_conv(batch, dtype, cin, cout, tol):
    grid = 8
    coords = random_voxels(batch, grid, 0.2, seed=batch)
    feats = torch.randn(len(coords), cin, dtype=dtype, requires_grad=True)
    conv = DownConv3d(cin, cout).to(dtype)
    out = conv(SparseTensor(coords, feats))
    assert out.stride == 2
    weight = dense_weight(conv.weight, 2).detach().requires_grad_()
    dense = F.conv3d(densify(coords, feats, batch, grid), weight, stride=2)
    expected = at(dense, out.coords, scale=2)
    assert torch.allclose(out.feats, expected, **tol)
    # every coarse voxel has a fine voxel in its cell, and only those
    parents = torch.unique(pack(torch.cat([coords[:, :1], coords[:, 1:] // 2 * 2], 1)))
    assert torch.equal(torch.sort(pack(out.coords)).values, parents)
    r = torch.randn_like(out.feats)
    grad_f, grad_w = torch.autograd.grad((out.feats * r).sum(), (feats, conv.weight))
    grad_fd, grad_wd = torch.autograd.grad((expected * r).sum(), (feats, weight))
    assert torch.allclose(grad_f, grad_fd, **tol)
    assert torch.allclose(dense_weight(grad_w, 2), grad_wd, **tol)


@pytest.mark.parametrize("batch", [1, 2])
def test_up_conv_equals_transposed_dense_conv(batch):
    grid = 8
    coords = random_voxels(batch, grid, 0.2, seed=10 + batch)
    fine = SparseTensor(coords, torch.zeros(len(coords), 1, dtype=torch.float64))
    coarse = DownConv3d(1, 1).double()(fine)
    feats = torch.randn(len(coarse.coords), 3, dtype=torch.float64, requires_grad=True)
    up = UpConv3d(3, 2).double()
    out = up(coarse.with_feats(feats))
    assert out.stride == 1 and torch.equal(out.coords, coords)
    # conv_transpose3d's weight is (cin, cout, 2, 2, 2)
    weight = up.weight.permute(1, 2, 0).reshape(3, 2, 2, 2, 2).detach().requires_grad_()
    dense_in = densify(torch.cat([coarse.coords[:, :1], coarse.coords[:, 1:] // 2], 1), feats,
                       batch, grid // 2)
    expected = at(F.conv_transpose3d(dense_in, weight, stride=2), coords)
    assert torch.allclose(out.feats, expected, **TOL)
    r = torch.randn_like(out.feats)
    grad_f, grad_w = torch.autograd.grad((out.feats * r).sum(), (feats, up.weight))
    grad_fd, grad_wd = torch.autograd.grad((expected * r).sum(), (feats, weight))
    assert torch.allclose(grad_f, grad_fd, **TOL)
    assert torch.allclose(grad_w.permute(1, 2, 0).reshape(3, 2, 2, 2, 2), grad_wd, **TOL)


def test_empty_and_single_voxel_inputs():
    conv, down = SubmanifoldConv3d(2, 3).double(), DownConv3d(2, 3).double()
    empty = SparseTensor(torch.zeros(0, 4, dtype=torch.int64),
                         torch.zeros(0, 2, dtype=torch.float64))
    assert conv(empty).feats.shape == (0, 3)
    assert down(empty).feats.shape == (0, 3)
    one = SparseTensor(torch.tensor([[0, -3, 4, 1]]), torch.ones(1, 2, dtype=torch.float64))
    out = conv(one).feats  # only the centre offset has a neighbour
    assert torch.allclose(out, one.feats @ conv.weight[13])
    coarse = down(one)
    assert coarse.coords.tolist() == [[0, -4, 4, 0]]
    up = UpConv3d(3, 2).double()(coarse)
    assert up.coords.tolist() == [[0, -3, 4, 1]] and up.feats.shape == (1, 2)


@pytest.mark.parametrize("layer", [SubmanifoldConv3d(4, 8), DownConv3d(4, 8)])
def test_the_weight_gradient_is_the_same_without_the_inputs_gradient(layer):
    """The first layer's input points need no gradient, which the backward then skips (on
    the compiled kernel where it is built, and on the torch path)."""
    from pcal.nn import kernels

    coords = random_voxels(2, 8, 0.3, seed=1)
    feats = torch.randn(len(coords), 4)
    for path in (kernels.torch_path, contextlib.nullcontext):
        grads = []
        for wants in (True, False):
            x = feats.clone().requires_grad_(wants)
            with path():
                layer.weight.grad = None
                layer(SparseTensor(coords, x)).feats.square().sum().backward()
            assert (x.grad is not None) == wants
            grads.append(layer.weight.grad)
        assert torch.equal(*grads)


def test_kernel_maps_are_cached_and_shared():
    coords = random_voxels(1, 6, 0.3, seed=0)
    x = SparseTensor(coords, torch.randn(len(coords), 2))
    a, b = SubmanifoldConv3d(2, 2), SubmanifoldConv3d(2, 2)
    y = b(a(x))
    assert y.maps is x.maps and len(x.maps.submanifold) == 1
    assert x.submanifold_pairs(3) is y.submanifold_pairs(3)


@pytest.mark.cuda
def test_ops_on_cuda_equal_cpu():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device: torch.cuda.is_available() is False")
    coords = random_voxels(2, 8, 0.3, seed=3)
    feats = torch.randn(len(coords), 4)
    layers = [SubmanifoldConv3d(4, 6), DownConv3d(6, 5), UpConv3d(5, 3)]
    x = SparseTensor(coords, feats)
    y = SparseTensor(coords.cuda(), feats.cuda())
    for layer in layers:
        x = layer(x)
        y = layer.to("cuda")(y)
        layer.to("cpu")
    assert torch.allclose(x.feats, y.feats.cpu(), atol=1e-4)
