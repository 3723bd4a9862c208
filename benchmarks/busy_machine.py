"""``pcal train`` beside one busy process: wall and CPU time of the same short run idle, and
beside ``python -c "while True: pass"`` with torch's own two threads (``--threads 2``, what
pcal did before ``--threads auto``) and with ``--threads auto``.

The run: target-only on simulated kitti64 scans at the label-efficiency benchmark's scale
(``epoch_throughput``'s), as a ``pcal train`` process. Median of ``--runs`` runs per case.

    python -m benchmarks.busy_machine [--scans 8] [--epochs 2] [--runs 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.epoch_throughput import SCALE
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.sim.simulate import simulate
from pcal.train.config import TrainConfig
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
                hog = subprocess.Popen(BUSY) if busy else None
                try:
                    time.sleep(0.5 if busy else 0)  # let the busy process start running
                    runs.append(timed_train(config, root / f"run{k}-{r}", threads))
                finally:
                    if hog is not None:
                        hog.kill()
                        hog.wait()
            wall = statistics.median(w for w, _, _ in runs)
            cpu = statistics.median(c for _, c, _ in runs)
            used = sorted({t for _, _, t in runs})
            print(f"{machine:5s} --threads {threads:4s} (used {used}): wall {wall:6.1f} s, "
                  f"CPU {cpu:6.1f} s", flush=True)


if __name__ == "__main__":
    main()
