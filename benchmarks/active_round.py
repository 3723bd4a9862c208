"""A whole active round: eval-mode inference + VCD selection + oracle annotation over a pool.

Simulated kitti64 scans (full size, ~115k points), a MinkUNet at width 0.25 on a 0.2 m grid,
``--threads`` threads, median of several rounds after a warm-up round. Baseline in the same
run: the inference pass alone over the same pool (what a round cannot do without).

    python -m benchmarks.active_round [--scans 8] [--rounds 3] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.nn.models import MinkUNet
from pcal.select.options import RoundOptions
from pcal.select.rounds import annotate_round, oracle, select_round
from pcal.select.store import LabelStore
from pcal.sim.simulate import simulate
from pcal.train.checkpoint import Task
from pcal.train.predictor import Predictor


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="pcal-bench-round-") as tmp:
        root = Path(tmp)
        simulate(root / "sim", "kitti64", args.scans)
        convert(root / "sim", root / "u", "semantickitti", TASKS["syn2kitti"])
        dataset = UnifiedDataset(root / "u")
        torch.manual_seed(0)
        model = MinkUNet(4, 19, 0.25).eval()
        predictor = Predictor(model, Task.of(dataset.manifest), 0.2, torch.device("cpu"))
        probabilities = predictor.probabilities
        store = LabelStore(root / "store")
        rounds, inference = [], []
        for r in range(args.rounds + 1):
            start = time.perf_counter()
            select_round(dataset, store, RoundOptions("vcd", seed=r), probabilities)
            annotate_round(dataset, store, oracle)
            elapsed = time.perf_counter() - start
            start = time.perf_counter()
            for scan_id in dataset.scan_ids("train"):
                probabilities(dataset.load(scan_id, with_labels=False))
            if r:  # round 0 warms up
                rounds.append(elapsed)
                inference.append(time.perf_counter() - start)
    full, infer = statistics.median(rounds), statistics.median(inference)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; {args.threads} threads; "
          f"{args.scans} kitti64 scans; median of {args.rounds} rounds after a warm-up")
    print(f"whole round (inference + VCD + oracle): {full:.2f} s = {args.scans / full:.2f} "
          f"scans/s; inference alone {infer:.2f} s; round / inference {full / infer:.2f}")


if __name__ == "__main__":
    main()
