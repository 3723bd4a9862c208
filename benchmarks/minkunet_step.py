"""One MinkUNet / SPVCNN training step (forward + backward + SGD) on a real scan, per width.

The real SemanticKITTI scan quantized at ``--voxel-size``; median of several steps after a
warm-up, ``--threads`` threads. Baseline in the same run: the forward pass alone (eval mode).

    python -m benchmarks.minkunet_step [--widths 0.25 0.5 1.0] [--voxel-size 0.05] [--runs 3]
"""

from __future__ import annotations

import argparse
import os
import platform

import numpy as np
import torch

from benchmarks.common import REAL_SEQUENCE, median_time
from pcal.datasets import kitti
from pcal.nn import MODELS, build_network
from pcal.train.data import collate, voxelize_scan
from pcal.train.losses import segmentation_loss


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=sorted(MODELS), default="minkunet")
    parser.add_argument("--widths", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    parser.add_argument("--voxel-size", type=float, default=0.05)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    points = np.array(kitti.read_points(REAL_SEQUENCE / "velodyne" / "000000.bin"))
    labels = (np.array(kitti.read_labels(REAL_SEQUENCE / "labels" / "000000.label")) & 0xFFFF) % 20
    batch = collate([voxelize_scan("00/000000", points, labels, args.voxel_size)])
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; {args.threads} threads; "
          f"{args.model}, {len(batch.inputs.coords):,} voxels at {args.voxel_size} m; median of "
          f"{args.runs}")
    for width in args.widths:
        torch.manual_seed(0)
        model = build_network(args.model, 4, 19, width)
        optimizer = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)

        def step(model=model, optimizer=optimizer):
            model.train()
            loss = segmentation_loss(model(batch.inputs), batch.labels)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

        def forward(model=model):
            model.eval()
            with torch.no_grad():
                model(batch.inputs)

        s, f = median_time(step, args.runs), median_time(forward, args.runs)
        print(f"width {width}: training step {s:.2f} s, forward alone {f:.2f} s, "
              f"step / forward {s / f:.2f}")


if __name__ == "__main__":
    main()
