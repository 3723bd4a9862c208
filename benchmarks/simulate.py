"""Simulation speed: one scan (scene build + ray cast + write), median over several scans.

Runs on one core (Open3D ray casting with one thread, BLAS with one thread). Baseline, measured
in the same run on the same scenes: Open3D's ray casting alone (scene BVH build + cast_rays).

    python -m benchmarks.simulate [--sensor kitti64] [--scans 10]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path

from pcal.sim.domains import DOMAINS
from pcal.sim.lidar import cast
from pcal.sim.scene import build_scene, make_street
from pcal.sim.simulate import Job, rng_for, run_job


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sensor", choices=sorted(DOMAINS), nargs="+",
                        default=["kitti64", "nuscenes32", "synthetic", "poss40"])
    parser.add_argument("--scans", type=int, default=10)
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; one thread; "
          f"median of {args.scans} scans after a warm-up")
    print(f"{'sensor':<11} {'points':>8} {'scan s':>8} {'cast-only s':>12} {'scan/cast':>10}")
    for sensor in args.sensor:
        domain = DOMAINS[sensor]
        whole, casting, points = [], [], []
        with tempfile.TemporaryDirectory(prefix="pcal-bench-sim-") as tmp:
            for index in range(args.scans + 1):
                job = Job("00", index)
                start = time.perf_counter()
                counts, _ = run_job((Path(tmp), sensor, 0, None, job))
                elapsed = time.perf_counter() - start
                street = make_street(rng_for(0, sensor, "00"), domain.stats)
                rng = rng_for(0, sensor, "00", index)
                parts = build_scene(street, rng, domain.stats, domain.sensor.range_max)
                start = time.perf_counter()
                cast(parts, domain.sensor, (0.0, street.sensor_y, domain.sensor.height), rng)
                cast_elapsed = time.perf_counter() - start
                if index:  # scan 0 warms up
                    whole.append(elapsed)
                    casting.append(cast_elapsed)
                    points.append(int(counts.sum()))
        w, c = statistics.median(whole), statistics.median(casting)
        print(f"{sensor:<11} {statistics.median(points):>8,.0f} {w:>8.3f} {c:>12.3f} "
              f"{w / c:>10.2f}")


if __name__ == "__main__":
    main()
