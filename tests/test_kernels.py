"""The compiled sparse-convolution kernel and batch norm against the pure-torch path they
replace (values and gradients within float32 rounding, on random sparse tensors and the real
scan), their independence from the thread count, and the choice between the two paths."""

from __future__ import annotations

import copy
import dataclasses
from types import SimpleNamespace

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pcal.nn import build_network, kernels, ops
from pcal.nn.ops import BatchNorm, DownConv3d, SubmanifoldConv3d, UpConv3d
from pcal.nn.sparse import SparseTensor

pytestmark = pytest.mark.skipif(not kernels.loaded(), reason=kernels.status()[1])


def _forward_backward(layer, coords, feats, seed=0):
    x = feats.detach().clone().requires_grad_()
    if isinstance(layer, UpConv3d):  # from the coarse voxels of ``coords`` back to them
        fine = SparseTensor(coords, torch.zeros(len(coords), 1))
        coarse = fine.downsample().coarse_coords
        x = feats[:len(coarse)].detach().clone().requires_grad_()
        out = layer(SparseTensor(coarse, x, 2, fine.maps)).feats
    else:
        out = layer(SparseTensor(coords, x)).feats
    r = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed))
    grads = torch.autograd.grad((out * r).sum(), (x, layer.weight))
    return out.detach(), grads


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([1, 3, 8, 16]),
       st.sampled_from([2, 8, 16, 24, 32, 40]), st.sampled_from(["sub3", "sub5", "down", "up"]),
       st.floats(0.05, 0.6))
def test_the_kernel_equals_the_torch_path(seed, cin, cout, kind, density):
    g = torch.Generator().manual_seed(seed)
    cells = torch.rand(2, 8, 8, 8, generator=g) < density
    coords = torch.nonzero(cells).to(torch.int64)
    feats = torch.randn(len(coords), cin, generator=g)
    torch.manual_seed(seed)
    layers = {"down": DownConv3d, "up": UpConv3d}
    layer = (layers[kind](cin, cout) if kind in layers else
             SubmanifoldConv3d(cin, cout, 3 if kind == "sub3" else 5))
    assert ops._compiled(feats)  # the compiled kernel runs here, the torch path below
    compiled = _forward_backward(layer, coords, feats, seed)
    with kernels.torch_path():
        assert not ops._compiled(feats)
        reference = _forward_backward(layer, coords, feats, seed)
    assert torch.allclose(compiled[0], reference[0], rtol=1e-4, atol=1e-5)
    for a, b in zip(compiled[1], reference[1]):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4)


def _step(net, batch):
    net.zero_grad()
    logits = net(batch.inputs)
    logits.square().mean().backward()
    return logits.detach(), [p.grad.clone() for p in net.parameters()]


def _real_batch(real, voxel_size):
    from pcal.datasets import kitti
    from pcal.train.data import collate, voxelize_scan

    points = kitti.read_points(real / "semantickitti/sequences/00/velodyne/000000.bin")
    return collate([voxelize_scan("00/000000", points, None, voxel_size)])


def test_a_minkunet_step_on_the_real_scan_matches(real):
    """The compiled step (convolutions and batch norm) against the pure-torch path in float64:
    float32's error over the network's depth, no more (the float32 torch path itself differs
    from float64 by about 2e-4 here)."""
    batch = _real_batch(real, 0.1)
    torch.manual_seed(0)
    net = build_network("minkunet", 4, 20, 0.25).train()
    state = {k: v.clone() for k, v in net.state_dict().items()}
    logits, grads = _step(net, batch)
    net.load_state_dict(state)
    inputs = dataclasses.replace(batch.inputs, feats=batch.inputs.feats.double())
    with kernels.torch_path():
        logits_ref, grads_ref = _step(net.double(), SimpleNamespace(inputs=inputs))
    assert torch.allclose(logits.double(), logits_ref, rtol=1e-3, atol=1e-4)
    for a, b in zip(grads, grads_ref):
        assert torch.nn.functional.cosine_similarity(a.double().flatten(), b.flatten(), 0) > 0.9999


def _norm_step(norm, feats, grad, relu):
    x = feats.detach().clone().requires_grad_()
    out = norm(SimpleNamespace(feats=x, with_feats=lambda f: f), relu=relu)
    grads = torch.autograd.grad((out * grad).sum(), (x, norm.weight, norm.bias))
    return out.detach(), grads, norm.running_mean.clone(), norm.running_var.clone()


def _near(value, reference, torch32, rtol, atol):
    """``value`` within (rtol, atol) of the float64 ``reference``, or at most twice as far
    from it as torch's own float32 result ``torch32`` (a batch of two nearly equal rows is
    ill-conditioned: there float32 itself cannot hold the tolerance)."""
    value, torch32 = value.double(), torch32.double()
    return (torch.allclose(value, reference, rtol=rtol, atol=atol)
            or (value - reference).abs().max() <= 2 * (torch32 - reference).abs().max())


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 3000), st.sampled_from([1, 3, 8, 24, 64]),
       st.floats(-50, 50), st.sampled_from([0.1, None]))
def test_the_compiled_batch_norm_matches_torchs(seed, rows, channels, centre, momentum):
    """Training-mode batch norm, far from zero mean too: output, gradients and running
    statistics (momentum, or the cumulative average) as torch's in float64."""
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(rows, channels, generator=g) * 3 + centre
    grad = torch.randn(rows, channels, generator=g)
    norm = BatchNorm(channels, momentum=momentum)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 2, generator=g)
        norm.bias.uniform_(-1, 1, generator=g)
    reference, torch32 = copy.deepcopy(norm).double(), copy.deepcopy(norm)
    assert ops._compiled(feats)
    for _ in range(2):  # the running statistics over two batches
        compiled = _norm_step(norm, feats, grad, False)
        with kernels.torch_path():
            expected = _norm_step(reference, feats.double(), grad.double(), False)
            float32 = _norm_step(torch32, feats, grad, False)
    (out, grads, mean, var), (out_ref, grads_ref, mean_ref, var_ref) = compiled, expected
    assert _near(out, out_ref, float32[0], rtol=1e-4, atol=1e-4)
    for a, b, c in zip(grads, grads_ref, float32[1]):
        assert _near(a, b, c, rtol=1e-3, atol=1e-3 * rows ** 0.5)
    assert _near(mean, mean_ref, float32[2], rtol=1e-5, atol=1e-4)
    assert _near(var, var_ref, float32[3], rtol=1e-4, atol=1e-4)
    assert norm.num_batches_tracked == reference.num_batches_tracked == 2


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 3000), st.sampled_from([1, 8, 24]))
def test_the_fused_relu_is_the_batch_norm_then_a_relu(seed, rows, channels):
    """The compiled batch norm with the ReLU fused gives the bits of the compiled batch norm
    and torch's ReLU after it: output and gradients."""
    g = torch.Generator().manual_seed(seed)
    feats, grad = torch.randn(rows, channels, generator=g), torch.randn(rows, channels, generator=g)
    norm = BatchNorm(channels)
    fused = _norm_step(norm, feats, grad, True)
    x = feats.clone().requires_grad_()
    out = torch.relu(norm(SimpleNamespace(feats=x, with_feats=lambda f: f)))
    unfused = out.detach(), torch.autograd.grad((out * grad).sum(), (x, norm.weight, norm.bias))
    assert torch.equal(fused[0], unfused[0])
    assert all(torch.equal(a, b) for a, b in zip(fused[1], unfused[1]))


def test_the_kernel_gives_the_same_bits_on_one_and_two_threads(torch_threads):
    """Each destination row is summed by one thread in a fixed order, and batch norm's chunks
    of rows added in order: the thread count changes no bit (torch's own matmuls and batch
    norm may; they are not the kernel's)."""
    g = torch.Generator().manual_seed(0)
    coords = torch.nonzero(torch.rand(2, 12, 12, 12, generator=g) < 0.3).to(torch.int64)
    feats = torch.randn(len(coords), 16, generator=g)
    plan = SparseTensor(coords, feats).submanifold_pairs(3).plan(13, len(coords), len(coords))
    weight = torch.randn(27, 16, 32, generator=g)
    grad = torch.randn(len(coords), 32, generator=g)
    rows = torch.randn(5000, 24, generator=g) + 3  # batch norm: several chunks of rows
    runs = []
    for count in (1, 2, 2):
        torch.set_num_threads(count)
        inputs, outputs, bounds, _ = plan.segments
        runs.append((*kernels.tile_pairs(inputs.long(), outputs.long(), bounds, len(coords),
                                         16),
                     kernels.neighbour_sum(feats, weight, plan.tiles(True, 16),
                                           plan.segments[3], 16, len(coords)),
                     kernels.neighbour_weight_grad(feats, grad, plan.segments, 27),
                     *kernels.batch_norm_forward(rows, torch.ones(24), torch.zeros(24), 1e-5),
                     *kernels.batch_norm_backward(rows.flip(0).contiguous(), rows, rows[0],
                                                  rows[1], torch.ones(24))))
    for other in runs[1:]:
        assert all(torch.equal(a, b) for a, b in zip(runs[0], other))


def test_tiles_hold_every_pair_once_in_tile_then_segment_order():
    src = torch.tensor([5, 6, 7, 8, 9])
    dst = torch.tensor([3, 0, 2, 0, 3])
    src32, dst32, ptr = kernels.tile_pairs(src, dst, torch.tensor([0, 2, 5]), 4, 2)
    assert dst32.tolist() == [0, 0, 3, 2, 3] and src32.tolist() == [6, 8, 5, 7, 9]
    assert ptr.tolist() == [0, 1, 2, 3, 5]  # tile 0: segment 0, 1; tile 1: segment 0, 1
    with pytest.raises(RuntimeError, match="two pairs of one row in one segment"):
        kernels.tile_pairs(src, torch.tensor([3, 3, 2, 0, 1]), torch.tensor([0, 2, 5]), 4, 2)


def test_the_path_is_chosen_by_the_cpu_the_build_and_the_environment(monkeypatch, tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma\n")
    assert kernels.variants_here(kernels.cpu_flags(cpuinfo)) == ["avx2"]
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 fma avx512f avx512vl\n")
    assert kernels.variants_here(kernels.cpu_flags(cpuinfo)) == ["avx512", "avx2"]
    assert kernels.variants_here(set()) == []
    monkeypatch.setenv(kernels.ENV, "torch")
    assert kernels.status() == (None, "pure torch (PCAL_KERNELS=torch)")
    monkeypatch.delenv(kernels.ENV)
    monkeypatch.setattr(kernels, "BUILD", tmp_path / "none")
    assert "not built" in kernels.status()[1]


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([1, 2, 4]), st.sampled_from([1, 3, 5]),
       st.floats(0.02, 0.6), st.integers(1, 3))
def test_the_compiled_kernel_map_is_the_torch_searchs(seed, stride, kernel, density, batch):
    """The same pairs in the same order: the layers downstream give the same bits."""
    from pcal.nn.sparse import submanifold_pairs

    g = torch.Generator().manual_seed(seed)
    cells = torch.rand(batch, 9, 9, 9, generator=g) < density
    coords = torch.nonzero(cells).to(torch.int64)
    coords[:, 1:] = coords[:, 1:] * stride - 4 * stride  # negative coordinates too
    coords = coords[torch.randperm(len(coords), generator=g)]
    compiled = submanifold_pairs(coords, stride, kernel)
    with kernels.torch_path():
        reference = submanifold_pairs(coords, stride, kernel)
    for a, b in zip(compiled.inputs + compiled.outputs, reference.inputs + reference.outputs):
        assert torch.equal(a, b)


def test_the_kernel_map_refuses_unsorted_keys():
    keys, order = torch.tensor([3, 1, 2]), torch.arange(3)
    with pytest.raises(RuntimeError, match="not sorted and unique"):
        kernels.offset_pairs(keys, order, torch.tensor([1]))
