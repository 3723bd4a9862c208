"""One MinkUNet training step (forward + cross-entropy on all points + backward + SGD), pcal
against spconv in the same run.

Scans: the real SemanticKITTI scan at 0.05 m, and the simulated kitti64 sample at the
label-efficiency benchmark's grid (0.2 m). For each scan and width: pcal at each of
``--threads``, spconv (``pip install -e '.[bench]'``; without it pcal's figures alone) at one
thread (its CPU backward is wrong with more), each the median of ``--runs`` steps after a
warm-up, measured ``--pairs`` times interleaved (pcal, spconv, pcal, spconv); the figure is the
median over the pairs. Each finished cell goes to ``benchmarks/results/minkunet_step.json``.

    python -m benchmarks.minkunet_step [--widths 0.25 0.5] [--threads 1 2] [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from benchmarks import spconv_minkunet
from benchmarks.common import REAL_SEQUENCE, median_time
from pcal.datasets import kitti
from pcal.fileio import atomic_write_text
from pcal.nn import build_network
from pcal.train.data import Batch, collate, voxelize_scan

RESULTS = Path(__file__).resolve().parent / "results" / "minkunet_step.json"
SAMPLE = Path(__file__).resolve().parents[1] / "data_samples" / "kitti64" / "sequences" / "00"
SCANS = {"real SemanticKITTI, 0.05 m": (REAL_SEQUENCE, 0.05),
         "simulated kitti64, 0.2 m": (SAMPLE, 0.2)}


def load_batch(sequence: Path, voxel_size: float) -> Batch:
    """Scan 000000 of ``sequence`` voxelized, with labels folded into 19 classes + ignored."""
    points = np.array(kitti.read_points(sequence / "velodyne" / "000000.bin"))
    labels = (np.array(kitti.read_labels(sequence / "labels" / "000000.label")) & 0xFFFF) % 20
    return collate([voxelize_scan("00/000000", points, labels, voxel_size)])


def pcal_step(batch: Batch, width: float) -> Callable[[], None]:
    torch.manual_seed(0)
    model = build_network("minkunet", 4, 19, width).train()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    target = batch.labels - 1

    def step() -> None:
        loss = torch.nn.functional.cross_entropy(model(batch.inputs), target, ignore_index=-1)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return step


def spconv_step(batch: Batch, width: float) -> Callable[[], None]:
    torch.manual_seed(0)
    model = spconv_minkunet.build(4, 19, width).train()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    target = batch.labels - 1

    def step() -> None:
        x = spconv_minkunet.sparse_input(batch.inputs.coords, batch.inputs.feats)
        logits = model(x, batch.inputs.inverse)
        loss = torch.nn.functional.cross_entropy(logits, target, ignore_index=-1)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return step


def timed(step: Callable[[], None], threads: int, runs: int) -> float:
    torch.set_num_threads(threads)
    return median_time(step, runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=float, nargs="+", default=[0.25, 0.5])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--pairs", type=int, default=2)
    args = parser.parse_args()
    missing = spconv_minkunet.available()
    if missing is None:
        spconv_minkunet.patch_cpu_backward()
    else:
        print(f"no spconv baseline: {missing}")
    results = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
               "cores": os.cpu_count(), "torch": torch.__version__, "runs": args.runs,
               "pairs": args.pairs, "cells": []}
    for scan, (sequence, voxel_size) in SCANS.items():
        batch = load_batch(sequence, voxel_size)
        for width in args.widths:
            cell = {"scan": scan, "voxels": len(batch.inputs.coords), "width": width}
            steps = {f"pcal {t} thr": (pcal_step(batch, width), t) for t in args.threads}
            if missing is None:
                steps["spconv 1 thr"] = (spconv_step(batch, width), 1)
            times: dict[str, list[float]] = {name: [] for name in steps}
            for _ in range(args.pairs):
                for name, (step, threads) in steps.items():
                    times[name].append(timed(step, threads, args.runs))
            cell["seconds"] = {name: statistics.median(t) for name, t in times.items()}
            if missing is None:
                base = cell["seconds"]["spconv 1 thr"]
                cell["ratio_to_spconv"] = {name: s / base for name, s in cell["seconds"].items()
                                           if name.startswith("pcal")}
            results["cells"].append(cell)
            atomic_write_text(RESULTS, json.dumps(results, indent=2))
            print(json.dumps(cell), flush=True)


if __name__ == "__main__":
    main()
