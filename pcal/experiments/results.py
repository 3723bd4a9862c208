"""A finished run's result (:class:`RunResult`, one JSON file per cell and seed) and the
comparisons made of them: intervals over seeds, paired differences, shares of a reference,
and the budget at which a strategy reaches a share of it.

Cells of one seed are paired: a seed fixes the data, the Source-only model and the order of
the scans, so differences are taken seed by seed.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from itertools import pairwise
from pathlib import Path

import numpy as np

from pcal.errors import BadFileError
from pcal.experiments.cells import Cell
from pcal.fileio import atomic_write_text, parse_json, read_text
from pcal.schema import from_dict
from pcal.stats import Interval, mean_interval, paired_difference


@dataclass(frozen=True)
class RunResult:
    """One finished run: its cell and seed, its final val mIoU (0-1), IoU per class (0-1,
    None: n/a; None for runs made before it was recorded) and curves per epoch, what it
    labelled, what it started from, and what it cost."""

    cell: str
    seed: int
    val_miou: float | None
    curve: list[float | None]
    loss_curve: list[float | None]
    epochs: int
    steps: int
    seconds: float
    threads: list[int]
    config: dict
    labelled_voxels: int | None = None
    labelled_points: int | None = None
    labelled_share: float | None = None
    start_miou: float | None = None
    machine: dict = field(default_factory=dict)
    class_iou: dict[str, float | None] | None = None

    @property
    def parsed(self) -> Cell:
        """The result's :class:`Cell`."""
        return Cell.parse(self.cell)

    def to_dict(self) -> dict:
        """Plain data for JSON."""
        return asdict(self)

    @classmethod
    def read(cls, path: Path) -> RunResult:
        """The result in ``path``; raises :class:`BadFileError` naming it for a bad one."""
        return from_dict(cls, parse_json(path, read_text(path)), path, "run result",
                         BadFileError)

    def write(self, path: Path) -> None:
        """Write the result to ``path`` atomically."""
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1))


#: cell name -> seed -> result
Table = dict[str, dict[int, RunResult]]


def by_cell(results: Iterable[RunResult]) -> Table:
    """``results`` as cell name -> seed -> result."""
    table: Table = {}
    for r in results:
        table.setdefault(r.cell, {})[r.seed] = r
    return table


def mious(table: Table, cell: str) -> dict[int, float]:
    """seed -> final val mIoU in points (0-100) of ``cell`` (the seeds that have one)."""
    return {s: 100 * r.val_miou for s, r in table.get(cell, {}).items()
            if r.val_miou is not None}


def start_mious(table: Table, cell: str) -> dict[int, float]:
    """seed -> val mIoU in points of the model each run of ``cell`` started from (ASFDA, ADA:
    its Source-only, as it was when the run began, whatever was made again since)."""
    return {s: 100 * r.start_miou for s, r in table.get(cell, {}).items()
            if r.start_miou is not None}


def interval(values: Mapping[int, float]) -> Interval | None:
    """The mean of ``values`` over seeds with its 95% interval; None where there is none."""
    return mean_interval(list(values.values())) if values else None


def share(values: Mapping[int, float], reference: Mapping[int, float]) -> Interval | None:
    """``values`` as % of ``reference``, seed by seed (the seeds both have); None where they
    share none."""
    seeds = [s for s in values if reference.get(s)]
    return mean_interval([100 * values[s] / reference[s] for s in seeds]) if seeds else None


def difference(a: Mapping[int, float], b: Mapping[int, float]) -> Interval | None:
    """``a - b`` seed by seed; None where they share no seed."""
    return paired_difference(a, b) if set(a) & set(b) else None


def budget_to_reach(shares: Mapping[int, float], level: float,
                    values: Mapping[int, float] | None = None) -> float | None:
    """The budget (voxels per scan) where a curve of ``shares`` (budget -> % of a reference)
    first reaches ``level`` %, interpolated linearly in log budget between the budgets
    around it; with ``values`` (budget -> a positive figure, such as the share of points
    labelled), that figure there, interpolated in the same way. None where the curve never
    reaches ``level`` (or ``values`` lacks a budget around it).

    Examples
    --------
    >>> round(budget_to_reach({5: 60.0, 20: 80.0, 80: 95.0}, 90.0), 1)  # between 20 and 80
    50.4
    >>> budget_to_reach({5: 95.0}, 90.0), budget_to_reach({5: 60.0}, 90.0)
    (5.0, None)
    >>> round(budget_to_reach({5: 60.0, 20: 100.0}, 80.0, values={5: 0.1, 20: 0.4}), 2)
    0.2
    """
    values = {b: float(b) for b in shares} if values is None else values
    points = sorted(shares.items())
    if points and points[0][1] >= level:
        return values.get(points[0][0])
    for (b0, s0), (b1, s1) in pairwise(points):
        if s0 < level <= s1:
            if b0 not in values or b1 not in values:
                return None
            t = (level - s0) / (s1 - s0)
            low, high = math.log(values[b0]), math.log(values[b1])
            return float(math.exp(low + t * (high - low)))
    return None


def budget_interval(curves: Mapping[int, Mapping[int, float]], level: float,
                    values: Mapping[int, Mapping[int, float]] | None = None
                    ) -> tuple[Interval | None, int]:
    """:func:`budget_to_reach` seed by seed (``curves``: seed -> budget -> share; ``values``:
    seed -> budget -> figure, as that function's) as an interval over the seeds that reach
    ``level``, and how many seeds never do: those run at the largest budget of any (a seed
    below ``level`` that has not run it yet is not counted). A seed that has not run the
    smallest budget of any is left out of the interval: where it first reaches ``level`` is
    not known yet."""
    smallest = min((min(c) for c in curves.values() if c), default=None)
    reached = {s: b for s, c in curves.items() if smallest in c and (b := budget_to_reach(
        c, level, None if values is None else values.get(s, {}))) is not None}
    largest = max((max(c) for c in curves.values() if c), default=None)
    never = [s for s, c in curves.items() if s not in reached and largest in c]
    return interval(reached), len(never)


def gain_of_longer(table: Table, cell: str, longer: str) -> Interval | None:
    """How many points the ``longer`` run of a cell adds over it, seed by seed: how far from
    converged the shorter run stopped."""
    return difference(mious(table, longer), mious(table, cell))


def fmt(value: Interval | None, digits: int = 1, unit: str = "") -> str:
    """``mean [low, high]`` (the mean alone where one seed gives no interval); ``-`` for
    none."""
    if value is None:
        return "-"
    if value.n < 2 or not np.isfinite(value.low):
        return f"{value.mean:.{digits}f}{unit} (n=1)"
    return f"{value.mean:.{digits}f}{unit} [{value.low:.{digits}f}, {value.high:.{digits}f}]"
