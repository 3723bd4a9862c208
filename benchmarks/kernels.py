"""The compiled sparse-convolution kernel against the pure-torch path: a MinkUNet training step
(forward, a loss on every point, backward) at the label-efficiency campaign's scale (the
simulated kitti64 sample, 0.2 m grid, two scans a step) and on the real SemanticKITTI scan at
0.05 m, width 0.25, in interleaved pairs; median seconds, ratio torch / compiled.

    python -m benchmarks.kernels --pairs 5 --threads 1
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from benchmarks.common import REAL_SEQUENCE, cpu_name
from pcal import threads
from pcal.fileio import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results" / "kernels.json"
#: The committed simulated kitti64 sample's train sequence.
SAMPLE = Path(__file__).resolve().parents[1] / "data_samples" / "kitti64" / "sequences" / "00"


def batches() -> dict:
    """The batches timed, by name."""
    from pcal.datasets import kitti
    from pcal.train.data import collate, voxelize_scan

    sample = kitti.read_points(SAMPLE / "velodyne" / "000000.bin")
    made = {"kitti64 sample, 0.2 m, 2 scans": collate(
        [voxelize_scan("a", sample, None, 0.2), voxelize_scan("b", sample, None, 0.2)])}
    real = REAL_SEQUENCE / "velodyne" / "000000.bin"
    if real.is_file():
        made["real scan, 0.05 m"] = collate([voxelize_scan("r", kitti.read_points(real), None,
                                                           0.05)])
    return made


def timed_step(net, batch) -> float:
    """Seconds of one step: forward, a loss on every point, backward."""
    start = time.perf_counter()
    net.zero_grad()
    net(batch.inputs).square().mean().backward()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--threads", default="1")
    args = parser.parse_args()
    count = threads.use(args.threads)
    import torch

    from pcal.nn import build_network, kernels, ops

    if not kernels.loaded():
        raise SystemExit(f"the compiled kernel is not loaded: {kernels.status()[1]}")
    compiled = ops._compiled
    paths = {"torch": lambda feats, base: False, "compiled": compiled}
    rows = {}
    for name, batch in batches().items():
        torch.manual_seed(0)
        net = build_network("minkunet", 4, 20, 0.25).train()
        times: dict[str, list[float]] = {path: [] for path in paths}
        for choose in paths.values():  # a warm-up of each (kernel maps, tables)
            ops._compiled = choose
            timed_step(net, batch)
        for _ in range(args.pairs):
            for path, choose in paths.items():
                ops._compiled = choose
                times[path].append(timed_step(net, batch))
        ops._compiled = compiled
        medians = {path: statistics.median(t) for path, t in times.items()}
        rows[name] = {**medians, "ratio": medians["torch"] / medians["compiled"],
                      "voxels": len(batch.inputs.coords)}
        print(f"{name}: torch {medians['torch']:.3f} s, compiled {medians['compiled']:.3f} s, "
              f"{rows[name]['ratio']:.2f}x")
    atomic_write_text(RESULTS, json.dumps({"cpu": cpu_name(), "threads": count,
                                           "variant": kernels.status()[0],
                                           "date": time.strftime("%Y-%m-%d"), "rows": rows},
                                          indent=1))


if __name__ == "__main__":
    main()
