"""The budget curve's cells, chosen as it goes: a curve (one setting and strategy, at one
seed) stops once it passes :data:`LEVEL` % of the seed's equal-step Target-only, and goes on to
:data:`EXTENDED_BUDGET` voxels per scan where its highest budget stays below it.

The curve's points are its cells at any budget whose result files are there, the stage of 5
voxels per scan included, so the decisions need nothing but the result files.
"""

from __future__ import annotations

from dataclasses import replace

from pcal.experiments import Cell, Experiment, RunResult
from pcal.experiments.cells import BUDGET
from pcal.experiments.experiment import Run
from pcal.experiments.report import REFERENCE

#: % of the equal-step Target-only that ends a curve (the paper's "near full supervision").
LEVEL = 90.0
#: The budget a curve goes on to where its highest one stays below :data:`LEVEL`.
EXTENDED_BUDGET = 160


def miou(experiment: Experiment, seed: int, cell: Cell) -> float | None:
    """The val mIoU of ``cell`` at ``seed`` where its result file is there."""
    path = experiment.result_path(Run(seed, cell))
    return RunResult.read(path).val_miou if path.is_file() else None


def shares(experiment: Experiment, seed: int, cell: Cell, budgets: list[int]
           ) -> dict[int, float]:
    """% of the seed's Target-only that ``cell``'s curve reaches at each of ``budgets``
    that has a result (none where the Target-only has none)."""
    reference = miou(experiment, seed, Cell.parse(REFERENCE))
    if not reference:
        return {}
    found = {b: miou(experiment, seed, replace(cell, budget=b)) for b in budgets}
    return {b: 100 * value / reference for b, value in found.items() if value is not None}


def curve_cells(experiment: Experiment) -> Experiment:
    """``experiment`` (one seed) with the cells its curves need now: an active cell is left
    out where its curve passed :data:`LEVEL` at a lower budget, and a cell at
    :data:`EXTENDED_BUDGET` is added where the curve's highest budget has run and stays
    below it."""
    seed = experiment.seeds[0]
    asked = [c.budget for c in experiment.cells if c.active]
    budgets, highest = sorted({BUDGET, EXTENDED_BUDGET, *asked}), max(asked, default=None)
    kept, added = [], []
    for cell in experiment.cells:
        if not cell.active:
            kept.append(cell)
            continue
        curve = shares(experiment, seed, cell, budgets)
        if any(share >= LEVEL for budget, share in curve.items() if budget < cell.budget):
            continue
        kept.append(cell)
        if cell.budget == highest < EXTENDED_BUDGET and curve.get(highest, LEVEL) < LEVEL:
            added.append(replace(cell, budget=EXTENDED_BUDGET))
    return replace(experiment, cells=tuple(kept + added))
