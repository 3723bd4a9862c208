"""Selection speed: voxelize at 0.25 m + score + pick top-1, per strategy, on one thread.

The real SemanticKITTI scan (124,668 points) with 19-class probabilities (softmax of random
logits, seeded). Baseline in the same run: a plain numpy version (int64 keys, ``np.unique``,
``bincount`` / ``maximum.at``, row-wise numpy scores). Also a pool of scans through
``select_round`` (loading, voxelizing, scoring, recording) in scans/s.

    python -m benchmarks.select [--runs 20] [--pool 100]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import REAL_SEQUENCE, median_time
from pcal.datasets import kitti
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.select.options import RoundOptions
from pcal.select.rounds import select_round
from pcal.select.store import LabelStore
from pcal.select.strategies import STRATEGIES, select_top_k
from pcal.voxel import voxelize


def plain_numpy(xyz: np.ndarray, probs: np.ndarray, strategy: str) -> int:
    """The baseline: the same selection written plainly in numpy."""
    coords = np.floor(xyz.astype(np.float64) / 0.25).astype(np.int64) + (1 << 17)
    keys = (coords[:, 0] << 36) | (coords[:, 1] << 18) | coords[:, 2]
    _, inverse = np.unique(keys, return_inverse=True)
    n_vox = inverse.max() + 1
    if strategy == "random":
        scores = np.random.default_rng(0).random(n_vox)
    elif strategy == "vcd":
        c = probs.shape[1]
        hist = np.bincount(inverse * c + probs.argmax(1), minlength=n_vox * c).reshape(n_vox, c)
        share = hist / hist.sum(1, keepdims=True)
        scores = -(share * np.log(np.where(share > 0, share, 1))).sum(1)
    else:
        if strategy == "entropy":
            point = -(probs * np.log(np.maximum(probs, 1e-30))).sum(1)
        else:
            top = np.sort(probs, axis=1)
            point = top[:, -1] - top[:, -2]
        scores = np.full(n_vox, -np.inf)
        np.maximum.at(scores, inverse, point)
        if strategy == "margin":
            scores = -scores
    return int(np.argmax(scores))


def pcal_select(xyz: np.ndarray, probs: np.ndarray, strategy: str) -> int:
    """pcal's path: voxelize, score, top-1."""
    voxels = voxelize(xyz, 0.25)
    rng = np.random.default_rng(0)
    scores = STRATEGIES[strategy](voxels, probs, None, rng, "max")
    return int(select_top_k(scores, np.ones(voxels.num_voxels, bool), 1, rng)[0])


def pool_rate(points: np.ndarray, labels: np.ndarray, probs: np.ndarray, scans: int,
              strategy: str) -> float:
    """Scans per second of select_round over ``scans`` copies of the scan."""
    with tempfile.TemporaryDirectory(prefix="pcal-bench-select-") as tmp:
        for i in range(scans):
            kitti.write_scan(Path(tmp) / "native", "00", i, points, labels)
        convert(Path(tmp) / "native", Path(tmp) / "u", "semantickitti", TASKS["syn2kitti"])
        dataset = UnifiedDataset(Path(tmp) / "u")
        start = time.perf_counter()
        select_round(dataset, LabelStore(Path(tmp) / "store"), RoundOptions(strategy),
                     lambda scan: probs)
        return scans / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--pool", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(1)
    root = REAL_SEQUENCE
    points = np.array(kitti.read_points(root / "velodyne" / "000000.bin"))
    labels = np.array(kitti.read_labels(root / "labels" / "000000.label"))
    logits = np.random.default_rng(0).normal(0, 3, (len(points), 19)).astype(np.float32)
    probs = np.exp(logits - logits.max(1, keepdims=True))
    probs /= probs.sum(1, keepdims=True)
    xyz = np.ascontiguousarray(points[:, :3])
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; one thread; "
          f"{len(points):,} points x 19 classes; median of {args.runs} runs")
    print(f"{'strategy':<9} {'pcal ms':>8} {'numpy ms':>9} {'speed-up':>9} "
          f"{'pool scans/s':>13}")
    for name in STRATEGIES:
        ours = 1000 * median_time(lambda name=name: pcal_select(xyz, probs, name), args.runs)
        base = 1000 * median_time(lambda name=name: plain_numpy(xyz, probs, name), args.runs)
        rate = pool_rate(points, labels, probs, args.pool, name)
        print(f"{name:<9} {ours:>8.2f} {base:>9.2f} {base / ours:>8.2f}x {rate:>13.1f}")
    read = 1000 * median_time(probs.copy, args.runs)
    print(f"(reading the probabilities once: {read:.2f} ms; no CUDA figures: no GPU on this "
          "machine)")


if __name__ == "__main__":
    main()
