"""Selection scored between epochs (``--select-mode eval``) or inside the training steps
(``online``, the official code): how many of the same voxels they pick, and the val mIoU.

For each seed: the label-efficiency benchmark's simulated synthetic -> kitti64 data and
Source-only model at the ``mini`` scale, then AL-vcd and ASFDA-vcd once per mode from the same
start. Reports, per setting, the overlap of the two modes' queried voxels (shared / all
queried by either, over every scan; in all rounds, and in round 1 alone) and each mode's final
val mIoU. Each finished
seed is written to ``benchmarks/results/select_modes/seedN.json`` at once; a rerun skips it.

    python -m benchmarks.select_modes --seeds 0 1 2     # about 8 minutes a seed on 2 cores
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pcal.datasets.unified import UnifiedDataset
from pcal.experiments import (
    Cell,
    Experiment,
    ExperimentConfig,
    Run,
    parse_cells,
    run_experiment,
)
from pcal.experiments.simulated import SIMULATED_TASKS, SimulatedSizes, make_task_data
from pcal.fileio import atomic_write_text
from pcal.select.options import SELECT_MODES
from pcal.select.store import LabelStore

#: The ``mini`` scale: 6 source and 8 target scans, the official recipe at width 0.25 on a
#: 0.2 m grid, 2 scans a step, active runs of 10 epochs with a round every 2.
SIZES = SimulatedSizes(6, 8)
MINI = ExperimentConfig(
    options={"width": 0.25, "voxel_size": 0.2, "batch_size": 2},
    settings={"source-only": {"epochs": 16}, "al": {"epochs": 10, "rounds_every": 2},
              "asfda": {"epochs": 10, "rounds_every": 2}},
    variants={mode: {"select_mode": mode} for mode in SELECT_MODES})

RESULTS = Path(__file__).resolve().parent / "results" / "select_modes"
TASK, CELLS = "synthetic->kitti64", ("AL-vcd", "ASFDA-vcd")


def queried_voxels(store: LabelStore, dataset: UnifiedDataset,
                   round_: int | None = None) -> set[tuple]:
    """Every (scan, i, j, k) the store queried (in ``round_`` only, where given)."""
    keys = set()
    for scan_id in dataset.scan_ids("train"):
        n = dataset.load(scan_id, with_labels=False).num_points
        keys |= {(scan_id, *row[1:4]) for row in store.load_scan(scan_id, n).queries.tolist()
                 if round_ in (None, row[0])}
    return keys


def overlap(a: set, b: set) -> float:
    """|a & b| / |a | b|."""
    return len(a & b) / max(len(a | b), 1)


def run_seed(work: Path, seed: int, device: str) -> dict:
    """Both modes of both cells on one seed's data and source model."""
    data = make_task_data(work / "data", TASK, SIZES, seed)
    cells = parse_cells(",".join(f"{c}+{m}" for c in CELLS for m in SELECT_MODES))
    exp = Experiment(SIMULATED_TASKS[TASK].class_map, data.target, data.source, work,
                     tuple(cells), (seed,), MINI, device)
    results = {r.cell: r for r in run_experiment(exp)}
    target = UnifiedDataset(data.target)
    result = {}
    for cell in CELLS:
        stores = {mode: LabelStore(exp.run_folder(Run(seed, Cell.parse(f"{cell}+{mode}")))
                                   / "labels") for mode in SELECT_MODES}
        picked = {mode: queried_voxels(store, target) for mode, store in stores.items()}
        first = {mode: queried_voxels(store, target, 1) for mode, store in stores.items()}
        result[cell] = {"val_miou": {mode: results[f"{cell.lower()}+{mode}"].val_miou
                                     for mode in SELECT_MODES},
                        "queried": len(picked["eval"]),
                        "shared": len(picked["eval"] & picked["online"]),
                        "overlap": overlap(picked["eval"], picked["online"]),
                        "round_1_overlap": overlap(first["eval"], first["online"])}
    return result


def markdown(per_seed: dict[int, dict], command: str) -> str:
    lines = ["# Selection in eval mode or online (synthetic->kitti64, mini scale)", "",
             f"Command: `{command}`; seeds {sorted(per_seed)}.", "",
             "| cell | seed | voxels queried per mode | shared | overlap (shared / either) | "
             "round 1 overlap | val mIoU % eval | val mIoU % online |",
             "|---|---|---|---|---|---|---|---|"]
    for seed, cells in sorted(per_seed.items()):
        for cell, r in cells.items():
            lines.append(f"| {cell} | {seed} | {r['queried']} | {r['shared']} | "
                         f"{100 * r['overlap']:.1f}% | {100 * r['round_1_overlap']:.1f}% | "
                         f"{100 * r['val_miou']['eval']:.1f} | "
                         f"{100 * r['val_miou']['online']:.1f} |")
    for cell in CELLS:
        overlap = np.mean([cells[cell]["overlap"] for cells in per_seed.values()])
        lines.append(f"\nMean overlap {cell}: {100 * overlap:.1f}%.")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--work", type=Path, default=RESULTS.parent / "tmp" / "select_modes")
    args = parser.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    per_seed = {}
    for seed in args.seeds:
        done = RESULTS / f"seed{seed}.json"
        if not done.exists():
            result = run_seed(args.work / f"seed{seed}", seed, args.device)
            atomic_write_text(done, json.dumps(result, indent=2))
        per_seed[seed] = json.loads(done.read_text())
    command = "python -m benchmarks.select_modes " + " ".join(sys.argv[1:])
    atomic_write_text(RESULTS / "summary.md", markdown(per_seed, command))
    print((RESULTS / "summary.md").read_text())


if __name__ == "__main__":
    main()
