"""One MinkUNet training step (forward + cross-entropy on all points + backward + SGD): pcal's
compiled kernel, pcal's pure-torch path and spconv in the same run; with ``--models``, the
other networks' steps beside it on pcal's active path (SPVCNN; SalsaNext on a 64 x 1024 range
image, PolarNet on the 480 x 360 x 32 polar grid: dense 2D convolutions, torch's own), as
seconds and scans per second of a training epoch at batch 1.

Scans: the real SemanticKITTI scan at 0.05 m, and the simulated kitti64 sample at the
label-efficiency benchmark's grid (0.2 m). For each scan and width: pcal-compiled (where the
kernel is built) and pcal-torch at each of ``--threads``, spconv (``pip install -e
'.[bench]'``; without it pcal's figures alone) at one thread (its CPU backward is wrong with
more), each the median of ``--runs`` steps after a warm-up, measured ``--pairs`` times
interleaved; the figure is the median over the pairs, with the ratios to spconv and of
pcal-torch to pcal-compiled. Each finished cell goes to
``benchmarks/results/minkunet_step.json``.

    python -m benchmarks.minkunet_step [--widths 0.25 0.5] [--threads 1 2] [--runs 3]
    python -m benchmarks.minkunet_step --models minkunet spvcnn salsanext polarnet \
        --widths 0.25 --out benchmarks/results/backbone_step.json
    python -m benchmarks.minkunet_step --device cuda --widths 0.25 0.5 1.0   # a GPU machine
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
from benchmarks.common import REAL_SEQUENCE, cpu_name, median_time
from pcal.datasets import kitti
from pcal.fileio import atomic_write_text
from pcal.nn import build_network, kernels
from pcal.train.data import Batch, collate, voxelize_scan

RESULTS = Path(__file__).resolve().parent / "results" / "minkunet_step.json"
#: The other networks, SalsaNext and PolarNet at their default projections.
BACKBONES = ("spvcnn", "salsanext", "polarnet")
SAMPLE = Path(__file__).resolve().parents[1] / "data_samples" / "kitti64" / "sequences" / "00"
SCANS = {"real SemanticKITTI, 0.05 m": (REAL_SEQUENCE, 0.05),
         "simulated kitti64, 0.2 m": (SAMPLE, 0.2)}


def load_batch(sequence: Path, voxel_size: float) -> Batch:
    """Scan 000000 of ``sequence`` voxelized, with labels folded into 19 classes + ignored."""
    points = np.array(kitti.read_points(sequence / "velodyne" / "000000.bin"))
    labels = (np.array(kitti.read_labels(sequence / "labels" / "000000.label")) & 0xFFFF) % 20
    return collate([voxelize_scan("00/000000", points, labels, voxel_size)])


def pcal_step(batch: Batch, width: float, device: str = "cpu",
              path: str = "compiled", network: str = "minkunet") -> Callable[[], None]:
    """One training step of pcal's ``network`` (MinkUNet) on ``batch``; ``path`` torch runs
    the pure-torch sparse convolution even where the compiled kernel is built."""
    torch.manual_seed(0)
    model = build_network(network, 4, 19, width)
    step = _training_step(model, lambda inputs: model(inputs), batch, device)
    if path == "compiled":
        return step

    def torch_step() -> None:
        with kernels.torch_path():
            step()

    return torch_step


def spconv_step(batch: Batch, width: float, device: str = "cpu") -> Callable[[], None]:
    """One training step of the same layout in spconv on ``batch``."""
    torch.manual_seed(0)
    model = spconv_minkunet.build(4, 19, width)
    return _training_step(model, lambda inputs: model(spconv_minkunet.sparse_input(
        inputs.coords, inputs.feats), inputs.inverse), batch, device)


def _training_step(model: torch.nn.Module, logits_of: Callable, batch: Batch,
                   device: str) -> Callable[[], None]:
    """Forward (``logits_of(inputs)``) + cross-entropy on all points + backward + SGD."""
    model.to(device).train()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    inputs, target = batch.inputs.to(device), (batch.labels - 1).to(device)

    def step() -> None:
        loss = torch.nn.functional.cross_entropy(logits_of(inputs), target, ignore_index=-1)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        _synchronize(device)

    return step


def _synchronize(device: str) -> None:
    """Wait for the GPU's queued work (so that the step's time is its own)."""
    if device != "cpu":
        torch.cuda.synchronize()


def _name(library: str, device: str, threads: int) -> str:
    return f"{library} {threads} thr" if device == "cpu" else f"{library} cuda"


def _pcal_paths(device: str) -> list[str]:
    """pcal's paths to time: on the CPU the compiled kernel (where built) and pure torch."""
    if device != "cpu":
        return ["torch"]
    return ["compiled", "torch"] if kernels.loaded() else ["torch"]


def timed(step: Callable[[], None], threads: int, runs: int) -> float:
    torch.set_num_threads(threads)
    return median_time(step, runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=float, nargs="+", default=[0.25, 0.5])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--models", nargs="+", default=["minkunet"],
                        choices=["minkunet", *BACKBONES],
                        help="minkunet: pcal-compiled, pcal-torch and spconv; the others: "
                             "pcal's active path")
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu",
                        help="cuda: one figure per width (no thread counts)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="the JSON results file")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("minkunet_step: --device cuda, but torch finds no CUDA device")
    missing = spconv_minkunet.available()
    if missing is None and args.device == "cpu":
        spconv_minkunet.patch_cpu_backward()
    else:
        print(f"no spconv baseline: {missing}")
    results = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
               "cpu": cpu_name(), "kernel": kernels.status()[1],
               "cores": os.cpu_count(), "torch": torch.__version__, "runs": args.runs,
               "pairs": args.pairs, "device": args.device, "cells": []}
    if args.device == "cuda":
        results["gpu"] = torch.cuda.get_device_name()
    threads = args.threads if args.device == "cpu" else [torch.get_num_threads()]
    for scan, (sequence, voxel_size) in SCANS.items():
        batch = load_batch(sequence, voxel_size)
        for width in args.widths:
            cell = {"scan": scan, "voxels": len(batch.inputs.coords), "width": width}
            steps = {}
            if "minkunet" in args.models:
                steps = {_name(f"pcal-{path}", args.device, t):
                         (pcal_step(batch, width, args.device, path), t)
                         for path in _pcal_paths(args.device) for t in threads}
            for network in (m for m in args.models if m in BACKBONES):
                steps.update({_name(network, args.device, t):
                              (pcal_step(batch, width, args.device, "compiled", network), t)
                              for t in threads})
            baseline = _name("spconv", args.device, 1 if args.device == "cpu" else threads[0])
            if missing is None and "minkunet" in args.models:
                steps[baseline] = (spconv_step(batch, width, args.device), threads[0])
            times: dict[str, list[float]] = {name: [] for name in steps}
            for _ in range(args.pairs):
                for name, (step, count) in steps.items():
                    times[name].append(timed(step, count, args.runs))
            cell["seconds"] = {name: statistics.median(t) for name, t in times.items()}
            cell["scans_per_s"] = {name: 1 / s for name, s in cell["seconds"].items()}
            if baseline in cell["seconds"]:
                base = cell["seconds"][baseline]
                cell["ratio_to_spconv"] = {name: s / base for name, s in cell["seconds"].items()
                                           if name.startswith("pcal")}
            cell["torch_over_compiled"] = {
                t: cell["seconds"][_name("pcal-torch", args.device, t)]
                / cell["seconds"][_name("pcal-compiled", args.device, t)]
                for t in threads if _name("pcal-compiled", args.device, t) in cell["seconds"]}
            results["cells"].append(cell)
            atomic_write_text(args.out, json.dumps(results, indent=2))
            print(json.dumps(cell), flush=True)


if __name__ == "__main__":
    main()
