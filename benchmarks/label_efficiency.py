"""Label efficiency on pcal's simulator: the paper's claims put to a fair test at CPU scale, a
campaign of :mod:`pcal.experiments` experiments (one per task and seed).

The protocol (preset ``fair``): every run follows the official recipe
(``pcal/configs/minkunet/TASK/SETTING.yaml``) at the preset's scale. The active cells train
50 epochs with rounds at epochs 0, 3, 6, 9, 12 (the official schedule), and are compared
with a Target-only run of the same optimizer steps (``target-only``) and one of twice as many
(``target-only+long``). ASFDA and ADA fine-tune the Source-only model at a tenth of the
official rule's peak learning rate (:data:`FINETUNE_LR_FACTOR`); the official rule is the
ablation ``+official-lr``. The stages run in the order that answers the most if stopped
early: (1) every task's cells at 5 voxels per scan, (2) the fine-tuning rate's ablation and
sensitivity, (3) the budget curve on synthetic->kitti64 (each curve stopping once past 90% of
Target-only, :mod:`benchmarks.budget_curve`), (4, 5) the many-scans regime (480
target train scans) and its 48-scan reference at the same scale, (6) the second task's
budget curve, (7-9) the paper's Table 4: AL with MinkUNet, SalsaNext and PolarNet at 10
voxels per scan on synthetic->poss40.

Each finished run is a result file under ``results/label_efficiency_PRESET/TASK/CELL/``
(commit them as they come); a rerun skips them, and a run stopped part-way (``--minutes``,
a kill) resumes from its checkpoint in ``--work``. ``--report`` writes the claims table
(``results/label_efficiency_PRESET.md``) and copies it into the README.

    python -m benchmarks.label_efficiency --preset fair --threads 1          # the campaign
    python -m benchmarks.label_efficiency --preset fair --pending            # what is left
    python -m benchmarks.label_efficiency --preset fair --report
    python -m benchmarks.label_efficiency --preset tiny                      # minutes
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from benchmarks.budget_curve import EXTENDED_BUDGET, LEVEL, curve_cells
from pcal import threads
from pcal.errors import BusyError
from pcal.experiments import (
    Cell,
    Experiment,
    ExperimentConfig,
    OutOfTimeError,
    RunResult,
    parse_cells,
)
from pcal.experiments.runner import (
    estimate_seconds,
    pending,
    run_experiment,
    seconds_per_step,
    time_a_step,
)
from pcal.experiments.simulated import (
    SIMULATED_TASKS,
    SimulatedSizes,
    make_task_data,
    task_data,
)
from pcal.signals import on_sigterm

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
#: ASFDA / ADA fine-tune at this factor on the official rule's peak learning rate. Fixed
#: before the runs, not tuned on val: the source model ends its own schedule at 0.1% of its
#: peak, and re-warming it to the from-scratch peak on a few hundred labelled voxels undoes
#: what it learnt (the earlier protocol's first fine-tuning epoch lost a median 16-18 points);
#: a tenth of the from-scratch rate is the usual choice for fine-tuning a trained network.
FINETUNE_LR_FACTOR = 0.1
#: The cells every task runs at 5 voxels per scan, in the order that answers the most claims
#: first (the settings' VCD cells, then Random's, then the longer Target-only).
MAIN_CELLS = ("source-only,target-only,asfda-vcd,al-vcd,ada-vcd,asfda-random,al-random,"
              "ada-random,target-only+long")
#: synthetic->kitti64's further cells: the official rule's ablation and the fine-tuning
#: rate's sensitivity (a third and three times the chosen factor).
LR_CELLS = "asfda-vcd+official-lr,ada-vcd+official-lr,asfda-vcd+lr-low,asfda-vcd+lr-high"
#: The many-scans regime's cells, in the same order (the claims' VCD cells first).
MANY_CELLS = "source-only,target-only,asfda-vcd,al-vcd,ada-vcd,asfda-random,al-random,ada-random"
BUDGET_CELLS = ("al-entropy,asfda-entropy,al-vcd@20,al-random@20,asfda-vcd@20,"
                "asfda-random@20,al-vcd@80,al-random@80,asfda-vcd@80,asfda-random@80")


@dataclass(frozen=True)
class Stage:
    """Cells of some tasks at some seeds, at one of the preset's scales."""

    name: str
    tasks: tuple[str, ...]
    cells: str
    seeds: tuple[int, ...] = (0, 1, 2)
    scale: str = "base"
    #: A budget curve: its cells chosen as it goes (:func:`benchmarks.budget_curve.curve_cells`)
    curve: bool = False

    def needed(self, experiment: Experiment) -> Experiment:
        """``experiment`` with the cells it needs now (a curve's, as far as it has run)."""
        return curve_cells(experiment) if self.curve else experiment


@dataclass(frozen=True)
class Scale:
    """Simulated data and the options over the recipes that fit them; ``data`` names the
    scale whose simulated data it trains on (None: its own)."""

    sizes: SimulatedSizes
    config: ExperimentConfig
    data: str | None = None


@dataclass(frozen=True)
class Preset:
    """Scales by name and the stages in the order run."""

    scales: dict[str, Scale]
    stages: tuple[Stage, ...]


def _config(width: float, voxel_size: float, batch_size: int, source_epochs: int,
            epochs: int, long_epochs: int) -> ExperimentConfig:
    """The campaign's options over the official recipes: the scale, the equal-step
    Target-only, and the fine-tuning rate (with its ablation and sensitivity variants)."""
    finetune = {"finetune_lr_factor": FINETUNE_LR_FACTOR}
    return ExperimentConfig(
        options={"width": width, "voxel_size": voxel_size, "batch_size": batch_size,
                 "source_batch_size": batch_size},
        settings={"source-only": {"epochs": source_epochs}, "target-only": {"epochs": epochs},
                  "al": {"epochs": epochs}, "asfda": {"epochs": epochs, **finetune},
                  "ada": {"epochs": epochs, **finetune}},
        variants={"long": {"epochs": long_epochs},
                  "official-lr": {"finetune_lr_factor": 1.0},
                  "lr-low": {"finetune_lr_factor": FINETUNE_LR_FACTOR / 3},
                  "lr-high": {"finetune_lr_factor": FINETUNE_LR_FACTOR * 3}})


def _backbone(model: str, base: Scale, **options) -> Scale:
    """``model`` (its ``pcal/configs/MODEL/`` recipes) on ``base``'s data at its width, grid
    and steps, with ``options`` over the model's recipe (its image or polar grid)."""
    config = base.config
    return Scale(base.sizes, ExperimentConfig(
        model=model, options={**config.options, **options},
        settings={k: v for k, v in config.settings.items() if k in ("target-only", "al")}),
        data="base")


ALL_TASKS = tuple(SIMULATED_TASKS)
PAIRED_TASK, SECOND_TASK = "synthetic->kitti64", "kitti64->nuscenes32"
#: The many-scans regime: 480 target train scans (5 sequences of 120, the last val), out to
#: 10 m on a 0.3 m grid; and its reference, 48 train scans at the same scale.
MANY = Scale(SimulatedSizes(64, 600, sequences=5, range_max=10.0),
             _config(0.25, 0.3, 2, source_epochs=60, epochs=50, long_epochs=100))
MANY_48 = Scale(SimulatedSizes(64, 60, sequences=5, range_max=10.0), MANY.config)
#: 48 target train + 16 val scans (4 sequences of 16), out to 15 m, a 0.2 m grid
BASE = Scale(SimulatedSizes(64, 64, sequences=4, range_max=15.0),
             _config(0.25, 0.2, 2, source_epochs=60, epochs=50, long_epochs=100))
#: The paper's Table 4 at CPU scale: AL with 10 voxels per scan (5 rounds of 2) on
#: synthetic->poss40, each backbone at the base scale's width and steps, on its data. SalsaNext's
#: image is the simulated Pandora's 40 beams by 1024 columns (the sensor has 1800, as the
#: paper's 1024 of the HDL-64E's 2048); PolarNet's grid keeps the official 0.1 m of distance
#: per cell out to the data's 15 m (120 cells from 3 m), 2 degrees of angle (180) and 0.28 m
#: of height (16 cells from -3 to 1.5 m).
TABLE4_TASK, TABLE4_CELLS = "synthetic->poss40", "target-only,al-vcd@10,al-random@10,al-vcd@20"
BACKBONES = {"minkunet": _backbone("minkunet", BASE),
             "salsanext": _backbone("salsanext", BASE, range_cols=1024),
             "polarnet": _backbone("polarnet", BASE, polar_rho_cells=120, polar_phi_cells=180,
                                   polar_z_cells=16, polar_rho_max=15.0)}
PRESETS = {
    "fair": Preset(
        scales={"base": BASE, "many": MANY, "many-48": MANY_48, **BACKBONES},
        stages=(Stage("5 voxels per scan", ALL_TASKS, MAIN_CELLS),
                Stage("fine-tuning rate", (PAIRED_TASK,), LR_CELLS),
                Stage("budget curve", (PAIRED_TASK,), BUDGET_CELLS, curve=True),
                Stage("many scans, the 48-scan reference", (PAIRED_TASK,), MANY_CELLS,
                      scale="many-48"),
                Stage("many scans", (PAIRED_TASK,), MANY_CELLS, scale="many"),
                Stage("second budget curve", (SECOND_TASK,), BUDGET_CELLS, curve=True),
                *(Stage(f"Table 4, {model}", (TABLE4_TASK,), TABLE4_CELLS, scale=model)
                  for model in BACKBONES))),
    "tiny": Preset(
        scales={"base": Scale(SimulatedSizes(4, 6, sequences=2, range_max=15.0),
                              _config(0.25, 0.3, 1, source_epochs=2, epochs=13,
                                      long_epochs=14))},
        stages=(Stage("5 voxels per scan", (PAIRED_TASK,), "source-only,target-only,"
                      "target-only+long,al-vcd,asfda-vcd,ada-vcd", seeds=(0, 1)),
                Stage("budget curve", (PAIRED_TASK,), "asfda-vcd@10", seeds=(0, 1),
                      curve=True))),
}


def task_slug(task: str) -> str:
    return task.replace("->", "-")


def experiments(preset_name: str, work: Path, results: Path, device: str,
                stages: list[Stage]) -> list[Experiment]:
    """One experiment per (stage, task, seed), in the order run (data made as needed)."""
    preset = PRESETS[preset_name]
    made = []
    for stage in stages:
        for task in stage.tasks:
            for seed in stage.seeds:
                scale = preset.scales[stage.scale]
                folder = work / stage.scale / task_slug(task) / f"seed{seed}"
                data = task_data(work / (scale.data or stage.scale) / task_slug(task)
                                 / f"seed{seed}" / "data", task)
                made.append(Experiment(
                    SIMULATED_TASKS[task].class_map, target=data.target, source=data.source,
                    out=folder, cells=tuple(parse_cells(stage.cells)), seeds=(seed,),
                    config=scale.config, device=device,
                    results=results / stage.scale / task_slug(task)))
    return made


def print_pending(chosen: list[tuple[str, Stage, Experiment]]) -> None:
    """The runs still to do, each with the minutes to expect where its data is made: from
    the finished runs of its task and scale (seconds per optimizer step), else from a
    training step timed now (validation and data loading not counted)."""
    total, known = 0, 0.0
    for task, stage, exp in chosen:
        todo, made = pending(stage.needed(exp)), exp.target.is_dir()
        rate = step_seconds(exp.results) if exp.results is not None else None
        how = ""
        if rate is None and todo and made:
            rate, how = time_a_step(exp.train_config(todo[0])), ", from a timed step"
        for run in todo:
            total += 1
            seconds = estimate_seconds(exp, run, rate) if made else None
            known += seconds or 0.0
            guess = "" if seconds is None else f" (about {seconds / 60:.0f} min{how})"
            print(f"  {stage.name}: {task} {run.title}{guess}")
    print(f"{total} runs to do" + (f"; the estimated ones about {known / 3600:.1f} h"
                                   if known else ""))
    if any(stage.curve for _, stage, _ in chosen):
        print(f"  (a budget curve drops its cells past {LEVEL:.0f}% of Target-only and adds "
              f"@{EXTENDED_BUDGET} where its highest budget stays below, as its runs finish)")


def step_seconds(results: Path) -> float | None:
    """The median seconds per optimizer step of the finished runs under ``results`` (one task
    at one scale), None before any."""
    return seconds_per_step(RunResult.read(path) for path in results.glob("*/seed*.json"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="fair")
    parser.add_argument("--stages", type=int, nargs="+", help="stage numbers (1-based; "
                        "default: all, in order)")
    parser.add_argument("--tasks", nargs="+", choices=[task_slug(t) for t in ALL_TASKS])
    parser.add_argument("--cells", help="only these cells (comma-separated, e.g. al-vcd)")
    parser.add_argument("--seeds", type=int, nargs="+")
    parser.add_argument("--minutes", type=float, default=150.0,
                        help="stop after the epoch that passes this much time")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", default="auto")
    parser.add_argument("--work", type=Path, help="data, runs and checkpoints (default: "
                        "results/tmp/PRESET)")
    parser.add_argument("--results", type=Path,
                        help="result files (default: results/label_efficiency_PRESET)")
    parser.add_argument("--report", action="store_true", help="only write the claims table")
    parser.add_argument("--pending", action="store_true", help="only list the runs to do")
    args = parser.parse_args()
    preset = PRESETS[args.preset]
    results = args.results or RESULTS / f"label_efficiency_{args.preset}"
    work = args.work or RESULTS / "tmp" / args.preset
    planned = tuple(f"{s.scale}/{task_slug(t)}" for s in preset.stages for t in s.tasks)
    if args.report:
        from benchmarks.label_claims import write_claims

        write_claims(results, ROOT / "README.md" if args.preset == "fair" else None, planned)
        return
    stages = [s for i, s in enumerate(preset.stages, 1) if not args.stages or i in args.stages]
    wanted = set(parse_cells(args.cells)) if args.cells else None
    chosen = []
    for stage in stages:
        for exp in experiments(args.preset, work, results, args.device, [stage]):
            task = next(t for t in stage.tasks if exp.out.parent.name == task_slug(t))
            if args.tasks and task_slug(task) not in args.tasks:
                continue
            if args.seeds and exp.seeds[0] not in args.seeds:
                continue
            if wanted is not None:
                exp = _only(exp, wanted)
                if not exp.cells:
                    continue
            chosen.append((task, stage, exp))
    if args.pending:
        print_pending(chosen)
        return
    print(f"{sum(len(pending(s.needed(e))) for _, s, e in chosen)} runs to do, threads "
          f"{threads.use(args.threads)}", flush=True)
    deadline = time.time() + 60 * args.minutes
    with on_sigterm(signal.default_int_handler):  # a kill unwinds as Ctrl-C does
        for task, stage, exp in chosen:
            if not pending(stage.needed(exp)):
                continue
            make_data_waiting(exp.target.parent, task, preset.scales[stage.scale].sizes,
                              exp.seeds[0])
            try:
                run_stage_experiment(stage, exp, deadline,
                                     lambda text, t=task: print(f"{t} {text}", flush=True))
            except OutOfTimeError as stop:
                print(f"out of time ({args.minutes:.0f} min) in {stop}: run again to resume")
                break
            except KeyboardInterrupt:
                print("stopped: run again to resume")
                raise SystemExit(130) from None
    from benchmarks.label_claims import write_claims  # the table of what is done so far

    write_claims(results, None, planned)


def run_stage_experiment(stage: Stage, experiment: Experiment, deadline: float,
                         on_event: Callable[[str], None]) -> None:
    """:func:`run_experiment` of the runs ``stage`` needs; a curve's one cell at a time, each
    chosen once the cells before it have their results."""
    if not stage.curve:
        run_experiment(experiment, deadline=deadline, on_event=on_event)
        return
    while True:
        needed = stage.needed(experiment)
        cell = next((r.cell for r in pending(needed) if r.cell in needed.cells), None)
        if cell is None:
            return
        run_experiment(replace(needed, cells=(cell,)), deadline=deadline, on_event=on_event)


def make_data_waiting(folder: Path, task: str, sizes: SimulatedSizes, seed: int,
                      wait_s: float = 30.0) -> None:
    """:func:`make_task_data`, waiting while another process (a second lane on the same new
    seed) makes the same data; once it has, they are there and kept."""
    while True:
        try:
            make_task_data(folder, task, sizes, seed)
            return
        except BusyError as busy:
            print(f"{busy}: waiting {wait_s:.0f} s", flush=True)
            time.sleep(wait_s)


def _only(exp: Experiment, wanted: set[Cell]) -> Experiment:
    return replace(exp, cells=tuple(c for c in exp.cells if c in wanted))


if __name__ == "__main__":
    sys.exit(main())
