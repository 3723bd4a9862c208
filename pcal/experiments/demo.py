"""``pcal demo``'s pipeline: simulate a synthetic source and a kitti64 target, convert both
with ``syn2kitti``, run the experiment Source-only / ASFDA-vcd / Target-only (Target-only with
the same optimizer steps as ASFDA, the reference of its share), evaluate the models (and on
the real SemanticKITTI scan, where given), render an error map and a category-frequency plot,
and write ``results.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from pcal.experiments.cells import parse_cells
from pcal.experiments.experiment import Experiment, ExperimentConfig, Run
from pcal.experiments.runner import run_experiment
from pcal.experiments.simulated import (
    SIMULATED_TASKS,
    SimulatedSizes,
    Stage,
    convert_real_target,
    make_task_data,
    no_progress,
)
from pcal.fileio import atomic_write_text
from pcal.train.checkpoint import LAST

TASK = "synthetic->kitti64"
CELLS = "source-only,asfda-vcd,target-only"


@dataclass(frozen=True)
class DemoPreset:
    """The demo's data and epochs: Source-only ``source_epochs``, ASFDA and Target-only
    ``epochs`` each (the same steps), ASFDA's 5 rounds ``rounds_every`` epochs apart."""

    sizes: SimulatedSizes
    source_epochs: int
    epochs: int
    rounds_every: int

    def config(self) -> ExperimentConfig:
        """The official recipe at width 0.25 on a 0.2 m grid, a scan a step, ASFDA at a tenth
        of the rule's learning rate (as the label-efficiency benchmark)."""
        return ExperimentConfig(
            options={"width": 0.25, "voxel_size": 0.2, "batch_size": 1},
            settings={"source-only": {"epochs": self.source_epochs},
                      "target-only": {"epochs": self.epochs},
                      "asfda": {"epochs": self.epochs, "rounds_every": self.rounds_every,
                                "finetune_lr_factor": 0.1}})


PRESETS = {"default": DemoPreset(SimulatedSizes(8, 8), source_epochs=12, epochs=10,
                                 rounds_every=2),
           "quick": DemoPreset(SimulatedSizes(2, 4), source_epochs=2, epochs=5, rounds_every=1)}


def demo_experiment(out: Path, preset: DemoPreset, stage: Stage = no_progress) -> Experiment:
    """The demo's experiment in ``out``, its data simulated and converted there."""
    data = make_task_data(out, TASK, preset.sizes, stage=stage)
    return Experiment(SIMULATED_TASKS[TASK].class_map, data.target, data.source, out,
                      tuple(parse_cells(CELLS)), (0,), preset.config(), device="cpu")


def run_demo(out: Path, preset: DemoPreset, real_data: Path | None = None,
             stage: Stage = no_progress, on_event=print) -> dict:
    """Run the pipeline into ``out`` (an interrupted one continues); returns the results,
    also written to ``out/results.json``."""
    from pcal.train.evaluation import evaluate_checkpoint

    start = time.perf_counter()
    exp = demo_experiment(out, preset, stage)
    results = {r.cell: r for r in run_experiment(exp, on_event=on_event)}
    real = convert_real_target(real_data, TASK, out / "real_kitti_u")
    settings = {}
    for cell in exp.cells:
        row = {"val_miou": results[cell.name].val_miou, "steps": results[cell.name].steps}
        if real is not None:
            checkpoint = exp.run_folder(Run(0, cell)) / LAST
            row["real_scan_miou"] = evaluate_checkpoint(checkpoint, real, "train", "cpu").miou
        settings[cell.title] = row
    asfda = results["asfda-vcd"]
    summary = {"preset": asdict(preset), "settings": settings,
               "labelled_share": asfda.labelled_share,
               "voxels_per_scan": asfda.labelled_voxels / _train_scans(exp),
               "images": render_demo(exp), "seconds": round(time.perf_counter() - start, 1)}
    atomic_write_text(out / "results.json", json.dumps(summary, indent=2))
    return summary


def _train_scans(exp: Experiment) -> int:
    from pcal.datasets.unified import UnifiedDataset

    return len(UnifiedDataset(exp.target).scan_ids("train"))


def render_demo(exp: Experiment) -> list[str]:
    """The error map of each cell on the first val scan and the frequency of the classes
    ASFDA-vcd queried against the target's; returns the images' paths."""
    from pcal.datasets.unified import UnifiedDataset
    from pcal.render.frequency import frequency_groups, render_frequency
    from pcal.render.scans import error_panel, render
    from pcal.select.store import LabelStore
    from pcal.train.predictor import Predictor

    dataset = UnifiedDataset(exp.target)
    scan = dataset.load(dataset.scan_ids("val")[0])
    panels = [error_panel(scan.points[:, :3], scan.labels, Predictor.load(
        exp.run_folder(Run(0, cell)) / LAST).labels(scan), cell.title) for cell in exp.cells]
    images = exp.out / "images"
    render(panels, images / "error_map.png", size=(1800, 650), extent=35)
    asfda = next(c for c in exp.cells if c.setting == "asfda")
    totals = LabelStore(exp.run_folder(Run(0, asfda)) / "labels").totals
    m = dataset.manifest
    groups = frequency_groups(m.point_counts["train"], [totals["class_counts"]], m.class_names)
    render_frequency(m.class_names, groups, ["whole target train split", "ASFDA-vcd queries"],
                     images / "frequency.png", log=True)
    return [str(images / "error_map.png"), str(images / "frequency.png")]
