"""Experiments on simulated tasks, shared by ``pcal demo`` and the label-efficiency benchmark.

An experiment simulates a task's source and target (two sequences each: train and val) and
converts them with the task's class map, builds the run of each cell (Source-only,
Target-only, and SETTING-strategy cells such as ``ASFDA-vcd``), trains or resumes each in
``RUNS/<cell>``, and evaluates the final models on the target's val split and, where given, on
the real SemanticKITTI scan.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.errors import OptionError, lookup
from pcal.select.strategies import STRATEGIES
from pcal.sim.domains import DOMAINS
from pcal.sim.simulate import simulate
from pcal.train.checkpoint import LAST
from pcal.train.config import ACTIVE, TrainConfig
from pcal.train.evaluation import evaluate_checkpoint
from pcal.train.loop import METRICS_NAME, fit

#: Voxels per scan that an active cell labels in all (the paper's 5), one per round.
BUDGET = 5
#: The recipe the recorded demo and `mini` label-efficiency figures were made with (pcal's
#: earlier defaults: plain cross-entropy, no clipping, cosine to zero); the learning rates are
#: each Scale's.
RECORDED_RECIPE = dict(loss="ce", label_smoothing=0.0, clip_grad_norm=None,
                       schedule="cosine-to-zero")
#: A recipe: setting -> the flat training options (names of ``TrainConfig.options()``) that
#: the Scale does not set.
Recipe = Callable[[str], Mapping[str, object]]


@dataclass(frozen=True)
class SimulatedTask:
    """A domain-adaptation task on the simulator: source and target sensors, class map."""

    source: str
    target: str
    class_map: str


SIMULATED_TASKS = {
    "synthetic->kitti64": SimulatedTask("synthetic", "kitti64", "syn2kitti"),
    "synthetic->poss40": SimulatedTask("synthetic", "poss40", "syn2poss"),
    "kitti64->nuscenes32": SimulatedTask("kitti64", "nuscenes32", "kitti2nus"),
    "nuscenes32->kitti64": SimulatedTask("nuscenes32", "kitti64", "nus2kitti"),
}


@dataclass(frozen=True)
class Scale:
    """Scan counts, model and schedule of an experiment.

    Source-only trains ``source_epochs`` at ``lr``, Target-only ``target_epochs`` at ``lr``;
    active cells train ``active_epochs`` with a round before epoch 0 and every
    ``rounds_every`` epochs, AL at ``lr`` and ASFDA / ADA (which start from the Source-only
    model) at ``finetune_lr`` (None: the recipe's rule, learning rate per sample x scans per
    step); ADA adds the source's loss for its first ``ada_source_epochs`` (None: all).
    Each side is simulated as ``sequences`` sequences (on the target the last is val), out
    to ``range_max`` metres (None: the sensor's range).
    """

    source_scans: int
    target_scans: int
    width: float
    voxel_size: float
    source_epochs: int
    target_epochs: int
    active_epochs: int
    rounds_every: int
    batch_size: int
    lr: float | None = 0.05
    finetune_lr: float | None = 0.002
    ada_source_epochs: int | None = None
    sequences: int = 2
    range_max: float | None = None


@dataclass(frozen=True)
class TaskData:
    """A simulated task, converted: the source and target dataset roots."""

    source: Path
    target: Path


#: A progress hook: (what, total) -> a context that yields the function advancing it by one.
Stage = Callable[[str, int], AbstractContextManager[Callable[[], None]]]


@contextlib.contextmanager
def no_progress(what: str, total: int) -> Iterator[Callable[[], None]]:
    """A :data:`Stage` that shows nothing."""
    yield lambda: None


def make_task_data(work: Path, task: str, scale: Scale, seed: int = 0,
                   stage: Stage = no_progress) -> TaskData:
    """Simulate (or finish simulating) and convert ``task``'s source and target in ``work``."""
    sim_task = get_task(task)
    made = {}
    for side, sensor, scans in (("source", sim_task.source, scale.source_scans),
                                ("target", sim_task.target, scale.target_scans)):
        native, unified = work / "native" / f"{side}_{sensor}", work / f"{side}_{sensor}_u"
        with stage(f"simulating {sensor}", scans) as advance:
            simulate(native, sensor, scans, sequences=scale.sequences, seed=seed,
                     range_max=scale.range_max, on_scan=advance)
        convert(native, unified, DOMAINS[sensor].dataset, TASKS[sim_task.class_map],
                side=side, overwrite=True)
        made[side] = unified
    return TaskData(made["source"], made["target"])


def get_task(name: str) -> SimulatedTask:
    """The simulated task ``name``; raises :class:`OptionError` for an unknown one."""
    return lookup(SIMULATED_TASKS, name, "--tasks", "task")


def active_cells(settings: tuple[str, ...] = ACTIVE,
                 strategies: tuple[str, ...] = tuple(STRATEGIES)) -> list[str]:
    """Cell names ``SETTING-strategy`` (e.g. ``ASFDA-vcd``) of every setting and strategy."""
    return [f"{setting.upper()}-{strategy}" for setting in settings for strategy in strategies]


def recorded_recipe(setting: str) -> Mapping[str, object]:
    """:data:`RECORDED_RECIPE` for every setting."""
    return RECORDED_RECIPE


def cell_config(cell: str, data: TaskData, runs: Path, scale: Scale, seed: int = 0,
                device: str = "cpu", recipe: Recipe = recorded_recipe) -> TrainConfig:
    """The run of one cell in ``runs/<cell, lower case>``: ``Source-only`` (validated on the
    target), ``Target-only``, or ``SETTING-strategy`` (ASFDA / ADA from Source-only's last.pt,
    ADA with the source's labels), with ``recipe(setting)``'s options under the scale's."""
    setting, strategy = _setting_of(cell)
    lr = scale.finetune_lr if setting in ("asfda", "ada") else scale.lr
    options = dict(recipe(setting), width=scale.width, voxel_size=scale.voxel_size,
                   batch_size=scale.batch_size, device=device, seed=seed,
                   **({} if lr is None else {"lr": lr}))
    out = str(runs / cell.lower())
    if setting == "source-only":
        return TrainConfig.of(setting, data.source, out, val=str(data.target),
                              epochs=scale.source_epochs, **options)
    if setting == "target-only":
        return TrainConfig.of(setting, data.target, out, epochs=scale.target_epochs, **options)
    if setting != "al":
        options["init"] = str(runs / "source-only" / LAST)
    if setting == "ada":
        options.update(source=str(data.source), source_batch_size=scale.batch_size,
                       source_epochs=scale.ada_source_epochs)
    return TrainConfig.of(setting, data.target, out, epochs=scale.active_epochs,
                          strategy=strategy, budget=BUDGET, per_round=1,
                          rounds_every=scale.rounds_every, **options)


def _setting_of(cell: str) -> tuple[str, str | None]:
    """(setting, strategy) of a cell name; raises :class:`OptionError` for an unknown one."""
    if cell in ("Source-only", "Target-only"):
        return cell.lower(), None
    setting, _, strategy = cell.lower().partition("-")
    if setting not in ACTIVE or strategy not in STRATEGIES:
        raise OptionError("--cells", f"unknown cell {cell!r} (Source-only, Target-only or "
                                     f"SETTING-strategy such as ASFDA-vcd)")
    return setting, strategy


def run_cell(cfg: TrainConfig, title: str, stage: Stage = no_progress,
             on_epoch: Callable[[dict], None] | None = None) -> list[dict]:
    """Train one run (or finish it, where an earlier run in its folder stopped), calling
    ``on_epoch(metrics)`` after each epoch; returns its metrics lines."""
    def epoch_done(metrics: dict) -> None:
        advance()
        if on_epoch is not None:
            on_epoch(metrics)

    with stage(f"training {title}", cfg.num_epochs) as advance:
        fit(cfg, resume=True, on_epoch=epoch_done)
    return metrics_of(Path(cfg.out))


def metrics_of(out: Path) -> list[dict]:
    """The metrics lines (one per epoch) of the run in ``out``."""
    return [json.loads(line) for line in (out / METRICS_NAME).read_text().splitlines()]


def final_miou(cfg: TrainConfig, data: Path, split: str) -> float:
    """mIoU of a run's last model on ``split`` of ``data``."""
    return evaluate_checkpoint(Path(cfg.out) / LAST, data, split, cfg.device).miou


def convert_real_target(real_data: Path | None, task: str, out: Path) -> Path | None:
    """The real SemanticKITTI scan of ``real_data`` converted as ``task``'s target into
    ``out`` (its one scan in split ``train``); None where the task's target is not kitti64 or
    no real data were given."""
    from pcal.datasets.real import convert_real_semantickitti

    sim_task = get_task(task)
    if real_data is None or sim_task.target != "kitti64":
        return None
    return convert_real_semantickitti(real_data, out, sim_task.class_map)
