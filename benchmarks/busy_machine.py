"""``pcal train`` beside one busy process: wall and CPU time of the same short run idle, and
beside ``python -c "while True: pass"`` with torch's own two threads (``--threads 2``, what
pcal did before ``--threads auto``) and with ``--threads auto``; then a scan's augmentation
beside it (its rotation, a product on numpy's BLAS) with BLAS on its own threads and on the
one ``pcal.threads.use`` gives it.

The run: target-only on simulated kitti64 scans at the label-efficiency benchmark's scale
(``epoch_throughput``'s), as a ``pcal train`` process. Median of ``--runs`` runs per case
(the augmentation: of 50 per case).

    python -m benchmarks.busy_machine [--scans 8] [--epochs 2] [--runs 2]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from benchmarks.epoch_throughput import SCALE
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.sim.simulate import simulate
from pcal.train.config import TrainConfig
from pcal.train.data import augment
from pcal.train.loop import METRICS_NAME

BUSY = [sys.executable, "-c", "while True: pass"]
CASES = [("idle", "auto", False), ("busy", "2", True), ("busy", "auto", True)]


def timed_train(config: Path, out: Path, threads: str) -> tuple[float, float, int]:
    """Wall seconds, CPU seconds and threads of one ``pcal train --config config`` run."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "cli.main", "--threads", threads, "train",
                    "--config", str(config), "--out", str(out)], check=True,
                   stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    first = json.loads((out / METRICS_NAME).read_text().splitlines()[0])
    return wall, cpu, first["threads"]


@contextlib.contextmanager
def busy_process():
    """A process that keeps one core busy while the block runs."""
    hog = subprocess.Popen(BUSY)
    try:
        time.sleep(0.5)  # let it start running
        yield
    finally:
        hog.kill()
        hog.wait()


def augment_ms(points, blas_threads: int | None, runs: int = 50) -> float:
    """Median milliseconds of :func:`augment` of ``points`` with numpy's BLAS on
    ``blas_threads`` (None: its own count)."""
    rng = np.random.default_rng(0)
    times = []
    with threadpool_limits(blas_threads, user_api="blas"):
        for _ in range(runs):
            start = time.perf_counter()
            augment(points, rng)
            times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--runs", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="pcal-bench-busy-") as tmp:
        root = Path(tmp)
        simulate(root / "sim", "kitti64", args.scans, sequences=1, seed=0)
        convert(root / "sim", root / "u", "semantickitti", TASKS["syn2kitti"], side="target")
        cfg = TrainConfig.of("target-only", root / "u", root / "run", epochs=args.epochs,
                             **SCALE)
        config = root / "run.json"
        config.write_text(json.dumps(cfg.to_dict()))
        print(f"{args.scans} kitti64 scans, {args.epochs} epochs, median of {args.runs} runs")
        for k, (machine, threads, busy) in enumerate(CASES):
            runs = []
            for r in range(args.runs):
                with busy_process() if busy else contextlib.nullcontext():
                    runs.append(timed_train(config, root / f"run{k}-{r}", threads))
            wall = statistics.median(w for w, _, _ in runs)
            cpu = statistics.median(c for _, c, _ in runs)
            used = sorted({t for _, _, t in runs})
            print(f"{machine:5s} --threads {threads:4s} (used {used}): wall {wall:6.1f} s, "
                  f"CPU {cpu:6.1f} s", flush=True)
        data = UnifiedDataset(root / "u")
        points = data.load(data.scan_ids("train")[0]).points
        with busy_process():
            own, one = augment_ms(points, None), augment_ms(points, 1)
        print(f"busy, a scan's augmentation ({len(points)} points): BLAS on its own threads "
              f"{own:.2f} ms, on one {one:.2f} ms ({own / one:.0f}x)", flush=True)


if __name__ == "__main__":
    main()
