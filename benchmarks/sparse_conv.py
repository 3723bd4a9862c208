"""Sparse convolution speed on the real SemanticKITTI scan quantized at 0.05 m.

A 3x3x3 submanifold convolution 32 -> 32, forward + backward including the kernel map, median
of several runs. Baseline in the same run: a plain prototype (one ``searchsorted`` per kernel
offset, autograd through gather / matmul / ``index_add``). With ``--models``, also MinkUNet
forward + backward per scan at widths 1.0 and 0.5.

    python -m benchmarks.sparse_conv [--threads 2] [--runs 10] [--models]
"""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import REAL_SEQUENCE, median_time
from pcal.datasets import kitti
from pcal.nn.models import MinkUNet, VoxelInput
from pcal.nn.ops import SubmanifoldConv3d
from pcal.nn.sparse import SparseTensor, kernel_offsets, pack
from pcal.voxel import voxelize

SCAN = REAL_SEQUENCE / "velodyne" / "000000.bin"


def prototype_conv(coords: torch.Tensor, feats: torch.Tensor, weight: torch.Tensor):
    """The baseline: per offset, a searchsorted, then gather -> matmul -> index_add."""
    keys = pack(coords)
    sorted_keys, order = torch.sort(keys)
    out = feats.new_zeros(len(feats), weight.shape[2])
    for k, offset in enumerate(kernel_offsets(3)):
        query = pack(coords + torch.cat([torch.zeros(1, dtype=torch.int64), offset]))
        pos = torch.searchsorted(sorted_keys, query).clamp(max=len(keys) - 1)
        hit = sorted_keys[pos] == query
        out = out.index_add(0, hit.nonzero().flatten(),
                            feats[order[pos[hit]]] @ weight[k])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--models", action="store_true", help="also time MinkUNet")
    parser.add_argument("--scan", type=Path, default=SCAN)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    points = np.array(kitti.read_points(args.scan))
    vm = voxelize(points[:, :3], 0.05)
    coords = torch.from_numpy(np.column_stack([np.zeros(vm.num_voxels, np.int64), vm.coords]))
    feats = torch.randn(vm.num_voxels, 32)
    conv = SubmanifoldConv3d(32, 32)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; torch {torch.__version__}, "
          f"{args.threads} threads; {vm.num_voxels:,} voxels; median of {args.runs} runs")

    def pcal_step():
        x = SparseTensor(coords, feats.clone().requires_grad_())  # a new tensor: a new map
        conv(x).feats.sum().backward()

    def prototype_step():
        f = feats.clone().requires_grad_()
        prototype_conv(coords, f, conv.weight).sum().backward()

    ours = median_time(pcal_step, args.runs)
    base = median_time(prototype_step, args.runs)
    map_only = median_time(lambda: SparseTensor(coords, feats).submanifold_pairs(3), args.runs)
    print(f"submanifold 3x3x3 32->32 fwd+bwd incl. map: pcal {ours:.3f} s "
          f"(map {map_only:.3f} s), prototype {base:.3f} s, speed-up {base / ours:.2f}x")
    if args.models:
        batch = VoxelInput(coords, torch.from_numpy(vm.mean(points).astype(np.float32)),
                           torch.from_numpy(vm.inverse), torch.from_numpy(points))
        for width in (1.0, 0.5):
            model = MinkUNet(4, 19, width)

            def step(model=model):
                model(batch).logsumexp(1).mean().backward()

            print(f"MinkUNet width {width}: fwd+bwd per scan "
                  f"{median_time(step, max(1, args.runs // 5)):.2f} s")


if __name__ == "__main__":
    main()
