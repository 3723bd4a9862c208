"""A whole training epoch against its bare steps: scans/s of ``pcal train``'s epochs (loading,
augmentation, voxelization, label reads and the steps) and of the same steps on batches made
beforehand, at the label-efficiency benchmark's scale (simulated kitti64 scans, 0.2 m grid,
width 0.25, 2 scans per step).

    python -m benchmarks.epoch_throughput [--scans 8] [--epochs 3] [--workers 0 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.sim.simulate import simulate
from pcal.train.checkpoint import build_model
from pcal.train.config import TrainConfig
from pcal.train.data import ScanDataset, collate
from pcal.train.loop import METRICS_NAME, _loss, fit

#: The recorded figures' options: plain cross-entropy, no clipping, cosine to zero.
SCALE = dict(width=0.25, voxel_size=0.2, batch_size=2, lr=0.05, loss="ce", label_smoothing=0.0,
             clip_grad_norm=None, schedule="cosine-to-zero")


def bare_steps(cfg: TrainConfig, data: UnifiedDataset, epochs: int) -> float:
    """Scans/s of the training steps alone, on the epoch's batches collated beforehand."""
    ids = data.scan_ids("train")
    scans = ScanDataset(data, ids, cfg.data.voxel_size, augment_seed=cfg.seed)
    batches = [collate([scans[i] for i in range(lo, min(lo + cfg.scans_per_step, len(ids)))])
               for lo in range(0, len(ids), cfg.scans_per_step)]
    torch.manual_seed(cfg.seed)
    net = build_model(cfg, data.manifest.num_classes).train()
    optimizer = torch.optim.SGD(net.parameters(), lr=0.01, momentum=0.9)
    rates = []
    for _ in range(epochs):
        start = time.perf_counter()
        for batch in batches:
            loss = _loss(cfg, net(batch.inputs), batch, "cpu")
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        rates.append(len(ids) / (time.perf_counter() - start))
    return statistics.median(rates[1:] or rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="pcal-bench-epoch-") as tmp:
        root = Path(tmp)
        simulate(root / "sim", "kitti64", args.scans, sequences=1, seed=0)
        convert(root / "sim", root / "u", "semantickitti", TASKS["syn2kitti"], side="target")
        data = UnifiedDataset(root / "u")
        base = TrainConfig.of("target-only", root / "u", root / "run", epochs=args.epochs,
                              **SCALE)
        bare = bare_steps(base, data, args.epochs)
        print(f"{len(data.scan_ids('train'))} train scans; bare steps {bare:.2f} scans/s",
              flush=True)
        for workers in args.workers:
            out = root / f"run{workers}"
            fit(base.with_options(out=str(out), workers=workers))
            lines = [json.loads(x) for x in (out / METRICS_NAME).read_text().splitlines()]
            epoch = statistics.median(m["scans_per_s"] for m in lines[1:] or lines)
            print(f"--workers {workers}: epochs {epoch:.2f} scans/s = {epoch / bare:.2f} of "
                  "the bare steps", flush=True)


if __name__ == "__main__":
    main()
