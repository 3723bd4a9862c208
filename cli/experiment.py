"""``pcal experiment``: the paper's table on your converted data (:mod:`pcal.experiments`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from cli.common import console, reports_errors, split_list
from pcal.errors import OptionError

app = typer.Typer()


@app.command("experiment", epilog="Example: pcal experiment --task syn2kitti --source syn_u "
                                  "--target kitti_u --cells al-vcd,al-random,asfda-vcd "
                                  "--seeds 0,1,2 --out exp")
@reports_errors
def experiment_cmd(
    target: Annotated[Path, typer.Option(help="The converted target dataset (its train split "
                                         "is labelled, its val split scored). E.g. --target "
                                         "kitti_u.")],
    out: Annotated[Path, typer.Option(help="The experiment's folder: runs/, results/, "
                                      "report.md, results.json, cells.png. Run the same "
                                      "command again to go on where it stopped. E.g. --out "
                                      "exp.")],
    cells: Annotated[str, typer.Option(help="Cells, comma-separated: SETTING[-STRATEGY]"
                                       "[@BUDGET][+VARIANT], e.g. source-only, target-only, "
                                       "al-vcd, asfda-random@20 (20 voxels per scan), "
                                       "ada-vcd+VARIANT (a variant of --config). Source-only "
                                       "is added where ASFDA / ADA need it.")],
    source: Annotated[Path | None, typer.Option(help="The converted source dataset "
                                                "(Source-only, ADA). E.g. --source syn_u.")
                      ] = None,
    task: Annotated[str | None, typer.Option(help="The task whose official recipes the runs "
                                             "follow (default: the target's, from its "
                                             "manifest). E.g. --task syn2kitti.")] = None,
    seeds: Annotated[str, typer.Option(help="Seeds, comma-separated; the runs of a seed are "
                                       "compared pairwise. E.g. --seeds 0,1,2.")] = "0",
    config: Annotated[Path | None, typer.Option(help="A YAML file of training options over "
                                                "the recipes: options (every run), settings "
                                                "(per setting), variants (per +VARIANT), "
                                                "model (the recipe family). E.g. --config "
                                                "cpu.yaml.")] = None,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda. E.g. --device cuda.")
                      ] = "auto",
    nproc: Annotated[int, typer.Option(min=1, help="Runs side by side, each on its share of "
                                       "the threads. E.g. --nproc 2.")] = 1,
    plan: Annotated[bool, typer.Option(help="Print the runs still to do and an estimate of "
                                       "their time, and start nothing.")] = False,
) -> None:
    """Run cells x seeds of one task (Source-only, Target-only, AL / ASFDA / ADA x strategy x budget), resumable, and write a report with intervals over seeds and paired differences."""  # noqa: E501
    from pcal.datasets.unified import UnifiedDataset
    from pcal.experiments import Experiment, ExperimentConfig, parse_cells, run_experiment
    from pcal.experiments.report import write_report

    if task is None:
        task = UnifiedDataset(target).manifest.task
    experiment = Experiment(task, target, source, out, tuple(parse_cells(cells)),
                            tuple(_seeds(seeds)), ExperimentConfig.load(config), device)
    experiment.check()
    if plan:
        print_plan(experiment)
        return
    results = run_experiment(experiment, nproc, on_event=console.print)
    report = write_report(out, f"pcal experiment: {task}, {target}", results)
    console.print(f"{len(results)} runs done. Report: {report}")


def _seeds(text: str) -> list[int]:
    values = split_list(text) or []
    if not values or not all(v.isdigit() for v in values):
        raise OptionError("--seeds", f"expected seeds such as 0,1,2, got {text!r}")
    return [int(v) for v in dict.fromkeys(values)]


def print_plan(experiment) -> None:
    """The runs still to do, their optimizer steps and the time to expect (from finished
    runs, else from a training step timed now)."""
    from pcal.experiments.runner import (
        estimate_seconds,
        pending,
        planned_steps,
        time_a_step,
    )

    todo = pending(experiment)
    step = time_a_step(experiment.train_config(todo[0])) if todo else None
    table = Table("run", "steps", "minutes", title=f"{len(todo)} of "
                  f"{len(experiment.runs())} runs to do in {experiment.out}")
    total = 0.0
    for run in todo:
        seconds = estimate_seconds(experiment, run, step) or 0.0
        total += seconds
        table.add_row(run.title, f"{planned_steps(experiment, run):,}", f"{seconds / 60:.0f}")
    console.print(table)
    console.print(f"About {total / 3600:.1f} h of training on this machine ({experiment.device}"
                  "), validation not counted.")
