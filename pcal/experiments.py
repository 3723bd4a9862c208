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
from collections.abc import Callable, Iterator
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
#: The recipe the recorded demo and label-efficiency figures were made with (pcal's earlier
#: defaults: plain cross-entropy, no clipping, cosine to zero, the source term in every ADA
#: epoch); the learning rates are each Scale's.
RECORDED_RECIPE = dict(loss="ce", label_smoothing=0.0, clip_grad_norm=None,
                       schedule="cosine-to-zero", source_epochs=None)


@dataclass(frozen=True)
class SimulatedTask:
    """A domain-adaptation task on the simulator: source and target sensors, class map."""

    source: str
    target: str
    class_map: str


SIMULATED_TASKS = {
    "synthetic->kitti64": SimulatedTask("synthetic", "kitti64", "syn2kitti"),
    "kitti64->nuscenes32": SimulatedTask("kitti64", "nuscenes32", "kitti2nus"),
}


@dataclass(frozen=True)
class Scale:
    """Scan counts, model and schedule of an experiment.

    Source-only trains ``source_epochs`` at ``lr``, Target-only ``target_epochs`` at ``lr``;
    active cells train ``active_epochs`` with a round before epoch 0 and every
    ``rounds_every`` epochs, AL at ``lr`` and ASFDA / ADA (which start from the Source-only
    model) at ``finetune_lr``.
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
    lr: float = 0.05
    finetune_lr: float = 0.002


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
            simulate(native, sensor, scans, sequences=2, seed=seed, on_scan=advance)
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


def cell_config(cell: str, data: TaskData, runs: Path, scale: Scale, seed: int = 0,
                device: str = "cpu") -> TrainConfig:
    """The run of one cell in ``runs/<cell, lower case>``: ``Source-only`` (validated on the
    target), ``Target-only``, or ``SETTING-strategy`` (ASFDA / ADA from Source-only's last.pt,
    ADA with the source's labels)."""
    common = dict(width=scale.width, voxel_size=scale.voxel_size, batch_size=scale.batch_size,
                  device=device, seed=seed, **RECORDED_RECIPE)
    out = str(runs / cell.lower())
    if cell == "Source-only":
        return TrainConfig.of("source-only", data.source, out, val=str(data.target),
                              epochs=scale.source_epochs, lr=scale.lr, **common)
    if cell == "Target-only":
        return TrainConfig.of("target-only", data.target, out, epochs=scale.target_epochs,
                              lr=scale.lr, **common)
    setting, _, strategy = cell.lower().partition("-")
    if setting not in ACTIVE or strategy not in STRATEGIES:
        raise OptionError("--cells", f"unknown cell {cell!r} (Source-only, Target-only or "
                                     f"SETTING-strategy such as ASFDA-vcd)")
    extra = {} if setting == "al" else {"init": str(runs / "source-only" / LAST)}
    if setting == "ada":
        extra["source"] = str(data.source)
    return TrainConfig.of(setting, data.target, out, epochs=scale.active_epochs,
                          strategy=strategy, budget=BUDGET, per_round=1,
                          rounds_every=scale.rounds_every,
                          lr=scale.lr if setting == "al" else scale.finetune_lr, **common,
                          **extra)


def run_cell(cfg: TrainConfig, title: str, stage: Stage = no_progress) -> list[dict]:
    """Train one run (or finish it, where an earlier run in its folder stopped); returns its
    metrics lines."""
    out = Path(cfg.out)
    with stage(f"training {title}", cfg.num_epochs) as advance:
        fit(cfg, resume=True, on_epoch=lambda _: advance())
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
