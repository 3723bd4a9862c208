"""Conversion speed: `pcal convert` on generated SemanticKITTI-format scans, in MB/s of input.

Baseline, measured in the same run on the same files: copying the scans and labels with
``shutil.copyfile`` (the I/O ceiling of any conversion). Prints the median of several runs.

    python -m benchmarks.convert [--scans 200] [--points 120000] [--runs 5] [--workers 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from pcal.datasets import kitti
from pcal.datasets.classmaps import RAW_CLASSES, TASKS
from pcal.datasets.convert import convert


def generate(root: Path, scans: int, points: int, seed: int = 0) -> int:
    """Write ``scans`` KITTI-format scans of ``points`` points; returns the input bytes."""
    rng = np.random.default_rng(seed)
    raw_ids = np.array(sorted(RAW_CLASSES["semantickitti"]), dtype=np.uint32)
    pts = rng.uniform(-80, 80, size=(points, 4)).astype(np.float32)
    pts[:, 3] = rng.uniform(0, 1, size=points)
    for i in range(scans):
        labels = rng.choice(raw_ids, size=points) | (rng.integers(0, 9, points, np.uint32) << 16)
        kitti.write_scan(root, f"{i % 10:02d}", i, np.roll(pts, i, axis=0), labels)
    return scans * points * (16 + 4)


def copy_all(src: Path, dst: Path) -> None:
    """The baseline: copy every scan and label file."""
    for path in src.rglob("*"):
        if path.is_file():
            target = dst / path.relative_to(src)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, target)


def timed(fn, runs: int, out: Path) -> list[float]:
    """Run ``fn(out)`` ``runs`` times after one warm-up, removing ``out`` before each."""
    times = []
    for i in range(runs + 1):
        shutil.rmtree(out, ignore_errors=True)
        start = time.perf_counter()
        fn(out)
        if i:  # run 0 warms the page cache
            times.append(time.perf_counter() - start)
    shutil.rmtree(out, ignore_errors=True)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=200)
    parser.add_argument("--points", type=int, default=120_000)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="pcal-bench-") as tmp:
        src, out = Path(tmp) / "src", Path(tmp) / "out"
        nbytes = generate(src, args.scans, args.points)
        task = TASKS["syn2kitti"]
        conv = timed(lambda o: convert(src, o, "semantickitti", task, workers=args.workers),
                     args.runs, out)
        copy = timed(lambda o: copy_all(src, o), args.runs, out)

    conv_mbs = nbytes / 1e6 / statistics.median(conv)
    copy_mbs = nbytes / 1e6 / statistics.median(copy)
    figures = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "scans": args.scans, "points_per_scan": args.points, "input_mb": nbytes / 1e6,
        "runs": args.runs, "workers": args.workers,
        "convert_s": conv, "copy_s": copy,
        "convert_mb_per_s_median": round(conv_mbs, 1),
        "copy_mb_per_s_median": round(copy_mbs, 1),
        "convert_over_copy": round(conv_mbs / copy_mbs, 3),
    }
    print(f"machine: {figures['machine']}; workers: {args.workers}")
    print(f"input: {args.scans} scans x {args.points} points = {nbytes / 1e6:.0f} MB; "
          f"median of {args.runs} runs after a warm-up")
    print(f"pcal convert   {conv_mbs:8.1f} MB/s   (runs: {', '.join(f'{t:.2f}' for t in conv)} s)")
    print(f"copy baseline  {copy_mbs:8.1f} MB/s   (runs: {', '.join(f'{t:.2f}' for t in copy)} s)")
    print(f"convert / copy {conv_mbs / copy_mbs:8.2f}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
