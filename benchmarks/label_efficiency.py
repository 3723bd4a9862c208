"""Label efficiency on pcal's simulator: the paper's Table 1, and mIoU against the budget.

For each task (synthetic -> kitti64, 19 classes; kitti64 -> nuscenes32, 7 classes):
Source-only, Target-only, and Random / Entropy / Margin / VCD in AL / ASFDA / ADA at 5 voxels
per scan, each as target val mIoU and % of Target-only, over ``--seeds`` seeds; plus mIoU
after 1..5 voxels per scan (the val mIoU at the end of each round's epochs) as a PNG. Results,
with the command, seeds and scan counts, go to ``benchmarks/results/label_efficiency_SCALE.*``.

    python -m benchmarks.label_efficiency --scale mini      # this 2-core machine, <= 90 min
    python -m benchmarks.label_efficiency --scale full      # meant for a GPU (--device cuda)
    python -m benchmarks.label_efficiency --scale tiny      # a few minutes: does it all run
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import REAL_DATA
from pcal.experiments import (
    BUDGET,
    SIMULATED_TASKS,
    Scale,
    active_cells,
    cell_config,
    convert_real_target,
    final_miou,
    make_task_data,
    run_cell,
)

RESULTS = Path(__file__).resolve().parent / "results"
SCALES = {
    "tiny": Scale(2, 4, 0.25, 0.3, source_epochs=2, target_epochs=5, active_epochs=BUDGET,
                  rounds_every=1, batch_size=1),
    "mini": Scale(6, 8, 0.25, 0.2, source_epochs=16, target_epochs=30,
                  active_epochs=2 * BUDGET, rounds_every=2, batch_size=2),
    "full": Scale(200, 200, 1.0, 0.05, source_epochs=50, target_epochs=50,
                  active_epochs=3 * BUDGET, rounds_every=3, batch_size=16, lr=0.01,
                  finetune_lr=0.01),
}
CELLS = ("Source-only", "Target-only", *active_cells())


def budget_curve(lines: list[dict], rounds_every: int) -> list[float]:
    """val mIoU after b = 1..BUDGET voxels per scan (the end of each round's epochs)."""
    return [lines[min(b * rounds_every, len(lines)) - 1]["val_miou"] for b in range(1, BUDGET + 1)]


def run_task(work: Path, task: str, scale: Scale, seed: int, device: str,
             real_data: Path | None) -> dict:
    """Every cell of one task and seed: target val mIoU, budget curves and, where the target is
    kitti64 and the real SemanticKITTI scan is there, mIoU on that real scan."""
    data = make_task_data(work / "data", task, scale, seed)
    configs = {cell: cell_config(cell, data, work / "runs", scale, seed, device)
               for cell in CELLS}
    result = {"cells": {}, "curves": {}}
    for name, cfg in configs.items():
        lines = run_cell(cfg, name)
        result["cells"][name] = lines[-1]["val_miou"]
        if cfg.active:
            result["curves"][name] = budget_curve(lines, scale.rounds_every)
    real = convert_real_target(real_data, task, work / "real_u")
    if real is not None:
        result["real_cells"] = {name: final_miou(cfg, real, "train")
                                for name, cfg in configs.items()}
    return result


def summarize(per_seed: list[dict]) -> dict:
    """Mean and spread (min, max) over seeds of every cell, and % of Target-only."""
    names = list(per_seed[0]["cells"])
    table = {}
    for name in names:
        values = np.array([s["cells"][name] for s in per_seed])
        target = np.array([s["cells"]["Target-only"] for s in per_seed])
        share = np.where(target > 0, values / np.maximum(target, 1e-12), np.nan)
        table[name] = {"miou": float(values.mean()), "min": float(values.min()),
                       "max": float(values.max()), "of_target_only": float(np.nanmean(share))}
    if "real_cells" in per_seed[0]:
        for name in names:
            values = np.array([s["real_cells"][name] for s in per_seed])
            table[name]["real_scan"] = {"miou": float(values.mean()), "min": float(values.min()),
                                        "max": float(values.max())}
    curves = {name: np.mean([s["curves"][name] for s in per_seed], axis=0).tolist()
              for name in per_seed[0]["curves"]}
    return {"table": table, "curves": curves}


def spread(cell: dict) -> str:
    """'mean (min-max)' in per cent."""
    return f"{100 * cell['miou']:.1f} ({100 * cell['min']:.1f}-{100 * cell['max']:.1f})"


def markdown(results: dict) -> str:
    lines = [f"# Label efficiency ({results['scale']}), {results['date']}", "",
             f"Command: `{results['command']}`; seeds {results['seeds']}; "
             f"{results['machine']}; {results['seconds']:.0f} s.", ""]
    for task, summary in results["tasks"].items():
        real = "real_scan" in next(iter(summary["table"].values()))
        lines += [f"## {task} (scans: {results['scans'][task]})", "",
                  "| | target val mIoU % (min-max over seeds) | % of Target-only |"
                  + (" real SemanticKITTI scan mIoU % |" if real else ""),
                  "|---|---|---|" + ("---|" if real else "")]
        for name, cell in summary["table"].items():
            lines.append(f"| {name} | {spread(cell)} | {100 * cell['of_target_only']:.0f} |"
                         + (f" {spread(cell['real_scan'])} |" if real else ""))
        lines.append("")
    return "\n".join(lines)


def plot_curves(results: dict, path: Path) -> None:
    """mIoU vs voxels per scan, one chart per task, one line per setting-strategy."""
    from pcal.render.scans import quiet_pyvista

    pv = quiet_pyvista()
    plotter = pv.Plotter(off_screen=True, window_size=[700 * len(results["tasks"]), 500],
                         shape=(1, len(results["tasks"])))
    colors = {"random": "gray", "entropy": "tab:blue", "margin": "tab:orange", "vcd": "tab:red"}
    styles = {"al": ":", "asfda": "-", "ada": "--"}
    for i, (task, summary) in enumerate(results["tasks"].items()):
        plotter.subplot(0, i)
        chart = pv.Chart2D()
        for name, curve in summary["curves"].items():
            setting, strategy = name.split("-")
            chart.line(np.arange(1, BUDGET + 1), 100 * np.asarray(curve),
                       color=colors[strategy], width=2.5, style=styles[setting.lower()],
                       label=name)
        chart.title = task
        chart.x_axis.label = "voxels per scan"
        chart.x_axis.tick_locations = list(range(1, BUDGET + 1))
        chart.x_axis.tick_labels = [str(b) for b in range(1, BUDGET + 1)]
        chart.y_axis.label = "target val mIoU %"
        plotter.add_chart(chart)
    plotter.screenshot(str(path))
    plotter.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", choices=sorted(SCALES), default="mini")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--tasks", nargs="+", choices=sorted(SIMULATED_TASKS),
                        default=list(SIMULATED_TASKS))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--work", type=Path, help="keep (and resume) the runs here")
    parser.add_argument("--real-data", type=Path, default=REAL_DATA,
                        help="real scans (semantickitti/) to evaluate the kitti64 models on")
    args = parser.parse_args()
    scale = SCALES[args.scale]
    work = args.work or RESULTS / "tmp" / args.scale
    start = time.perf_counter()
    tasks = {}
    for task in args.tasks:
        per_seed = [run_task(work / task.replace(">", "") / f"seed{seed}", task, scale, seed,
                             args.device, args.real_data) for seed in args.seeds]
        tasks[task] = summarize(per_seed)
        print(f"{task}: " + ", ".join(f"{k} {100 * v['miou']:.1f}"
                                      for k, v in tasks[task]["table"].items()), flush=True)
    results = {
        "scale": args.scale, "seeds": args.seeds, "device": args.device,
        "command": "python -m benchmarks.label_efficiency " + " ".join(sys.argv[1:]),
        "machine": f"{platform.machine()}", "date": time.strftime("%Y-%m-%d"),
        "scans": {t: f"{scale.source_scans} source, {scale.target_scans} target" for t in tasks},
        "preset": scale.__dict__, "tasks": tasks, "seconds": time.perf_counter() - start,
    }
    RESULTS.mkdir(exist_ok=True)
    stem = RESULTS / f"label_efficiency_{args.scale}"
    stem.with_suffix(".json").write_text(json.dumps(results, indent=2))
    stem.with_suffix(".md").write_text(markdown(results))
    plot_curves(results, stem.with_suffix(".png"))
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    print(f"Wrote {stem}.json, .md and .png ({results['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
