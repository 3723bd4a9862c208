"""Simulated tasks, for ``pcal demo`` and the label-efficiency benchmark: a task's source and
target simulated (sequences of scans; on the target the last is val) and converted with the
task's class map, ready for an :class:`~pcal.experiments.experiment.Experiment`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path

from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.manifest import MANIFEST_NAME
from pcal.errors import lookup
from pcal.sim.domains import DOMAINS
from pcal.sim.simulate import simulate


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
class SimulatedSizes:
    """How much a simulated task holds: scans per side, each side as ``sequences`` sequences
    (on the target the last is val), out to ``range_max`` metres (None: the sensor's
    range)."""

    source_scans: int
    target_scans: int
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


def task_data(work: Path, task: str) -> TaskData:
    """Where :func:`make_task_data` puts ``task``'s converted source and target in ``work``."""
    sim_task = get_task(task)
    return TaskData(work / f"source_{sim_task.source}_u", work / f"target_{sim_task.target}_u")


def make_task_data(work: Path, task: str, sizes: SimulatedSizes, seed: int = 0,
                   stage: Stage = no_progress) -> TaskData:
    """Simulate (or finish simulating) and convert ``task``'s source and target in ``work``
    (each converted once: a finished conversion is kept)."""
    sim_task = get_task(task)
    made = task_data(work, task)
    for side, sensor, scans, unified in (
            ("source", sim_task.source, sizes.source_scans, made.source),
            ("target", sim_task.target, sizes.target_scans, made.target)):
        native = work / "native" / f"{side}_{sensor}"
        if (unified / MANIFEST_NAME).is_file():
            continue
        with stage(f"simulating {sensor}", scans) as advance:
            simulate(native, sensor, scans, sequences=sizes.sequences, seed=seed,
                     range_max=sizes.range_max, on_scan=advance)
        convert(native, unified, DOMAINS[sensor].dataset, TASKS[sim_task.class_map],
                side=side, overwrite=True)
    return made


def get_task(name: str) -> SimulatedTask:
    """The simulated task ``name``; raises :class:`OptionError` for an unknown one."""
    return lookup(SIMULATED_TASKS, name, "--tasks", "task")


def convert_real_target(real_data: Path | None, task: str, out: Path) -> Path | None:
    """The real SemanticKITTI scan of ``real_data`` converted as ``task``'s target into
    ``out`` (its one scan in split ``train``); None where the task's target is not kitti64 or
    no real data were given."""
    from pcal.datasets.real import convert_real_semantickitti

    sim_task = get_task(task)
    if real_data is None or sim_task.target != "kitti64":
        return None
    return convert_real_semantickitti(real_data, out, sim_task.class_map)
