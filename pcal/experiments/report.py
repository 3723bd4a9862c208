"""An experiment's report: ``report.md`` (the cells' mIoU with 95% intervals over seeds and
as % of Target-only, the paired differences, the voxels per scan and share of points that
reach 80% and 90% of Target-only), ``results.json`` (every result and the same figures) and
``cells.png``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from pcal.experiments.cells import Cell
from pcal.experiments.results import (
    RunResult,
    Table,
    budget_interval,
    by_cell,
    difference,
    fmt,
    interval,
    mious,
    share,
    start_mious,
)
from pcal.fileio import atomic_path, atomic_write_text
from pcal.stats import Interval

#: The reference of "% of Target-only" and its longer run (where the experiment has one).
REFERENCE, LONG_REFERENCE = "target-only", "target-only+long"
#: The shares of Target-only whose budget the report gives.
LEVELS = (80.0, 90.0)


def cells_of(table: Table) -> list[Cell]:
    """The table's cells in a reading order: supervised first, then by setting, strategy,
    budget, variant."""
    order = ("source-only", "target-only", "al", "asfda", "ada")
    return sorted((Cell.parse(name) for name in table),
                  key=lambda c: (order.index(c.setting), c.variant or "", c.strategy or "",
                                 c.budget or 0))


def cell_rows(table: Table) -> list[dict]:
    """Per cell: its seeds, mIoU, % of Target-only and of its longer run, labelled share."""
    reference, long = mious(table, REFERENCE), mious(table, LONG_REFERENCE)
    rows = []
    for cell in cells_of(table):
        values = mious(table, cell.name)
        labelled = [r.labelled_share for r in table[cell.name].values()
                    if r.labelled_share is not None]
        rows.append({"cell": cell.name, "title": cell.title, "seeds": sorted(table[cell.name]),
                     "miou": interval(values), "of_target_only": share(values, reference),
                     "of_long_target_only": share(values, long),
                     "labelled_share": 100 * sum(labelled) / len(labelled) if labelled else None})
    return rows


def paired_rows(table: Table) -> list[tuple[str, Interval]]:
    """Paired differences in points: VCD minus each other strategy of its setting, budget and
    variant; ASFDA minus Source-only (the model each run started from, as its result
    records it: Source-only may have been made again since), ADA minus ASFDA, ASFDA minus AL
    per strategy."""
    pairs = []
    cells = cells_of(table)
    for cell in cells:
        if cell.strategy == "vcd":
            pairs += [(cell, other) for other in cells
                      if other.active and other.strategy != "vcd"
                      and (other.setting, other.budget, other.variant)
                      == (cell.setting, cell.budget, cell.variant)]
        if cell.setting == "asfda" and not cell.variant:
            pairs.append((cell, Cell("source-only")))
            pairs += [(cell, Cell("al", cell.strategy, cell.budget))]
        if cell.setting == "ada" and not cell.variant:
            pairs.append((cell, Cell("asfda", cell.strategy, cell.budget)))
    rows = []
    for a, b in pairs:
        reference = mious(table, b.name)
        if b == a.start:  # the model each run started from as it was then, where recorded
            reference = start_mious(table, a.name) or reference
        value = difference(mious(table, a.name), reference)
        if value is not None:
            rows.append((f"{a.title} - {b.title}", value))
    return rows


@dataclass(frozen=True)
class BudgetRow:
    """A (setting, strategy, variant) run at several budgets: its seeds and, per level of
    :data:`LEVELS`, the voxels per scan to reach it (an interval over the seeds that do, and
    how many never do within the budgets run) and the % of points labelled there."""

    title: str
    seeds: int
    budgets: dict[float, tuple[Interval | None, int]]
    points: dict[float, Interval | None]


def budget_rows(table: Table) -> list[BudgetRow]:
    """A :class:`BudgetRow` per (setting, strategy, variant) run at several budgets."""
    reference = mious(table, REFERENCE)
    curves: dict[Cell, dict[int, dict[int, float]]] = {}
    labelled: dict[Cell, dict[int, dict[int, float]]] = {}
    for cell in cells_of(table):
        if cell.active:
            family = Cell(cell.setting, cell.strategy, None, cell.variant)
            for seed, value in share_by_seed(mious(table, cell.name), reference).items():
                curves.setdefault(family, {}).setdefault(seed, {})[cell.budget] = value
                if (points := table[cell.name][seed].labelled_share) is not None:
                    labelled.setdefault(family, {}).setdefault(seed, {})[cell.budget] = \
                        100 * points
    return [BudgetRow(family.title, len(by_seed),
                      {level: budget_interval(by_seed, level) for level in LEVELS},
                      {level: budget_interval(by_seed, level, labelled.get(family, {}))[0]
                       for level in LEVELS})
            for family, by_seed in curves.items() if max(len(c) for c in by_seed.values()) > 1]


def share_by_seed(values: dict[int, float], reference: dict[int, float]) -> dict[int, float]:
    """``values`` as % of ``reference``, seed by seed."""
    return {s: 100 * v / reference[s] for s, v in values.items() if reference.get(s)}


def write_report(out: Path, title: str, results: Iterable[RunResult]) -> Path:
    """Write ``report.md``, ``results.json`` and ``cells.png`` into ``out``; returns the
    report's path."""
    table = by_cell(results)
    rows = cell_rows(table)
    atomic_write_text(out / "results.json", json.dumps({
        "title": title, "cells": [_plain(row) for row in rows],
        "paired": {name: value.to_dict() for name, value in paired_rows(table)},
        "budgets": [_budget_plain(row) for row in budget_rows(table)],
        "runs": [r.to_dict() for cell in table.values() for r in cell.values()]}, indent=1))
    if rows:
        plot_cells(rows, out / "cells.png", title)
    report = out / "report.md"
    atomic_write_text(report, markdown(title, table, rows))
    return report


#: What the cells' table shows.
CELLS_INTRO = ("Val mIoU (%) of each cell's last model, the mean over seeds with its 95% "
               "Student-t interval; % of Target-only seed by seed (the runs of one seed share "
               "data and start model).")


def cell_table(rows: list[dict]) -> list[str]:
    """The lines of the cells' table (from :func:`cell_rows`): seeds, mIoU, % of Target-only
    and of its longer run, share of points labelled."""
    lines = ["| cell | seeds | val mIoU % | % of Target-only | % of Target-only+long | "
             "labelled points % |", "|---|---|---|---|---|---|"]
    for row in rows:
        labelled = "-" if row["labelled_share"] is None else f"{row['labelled_share']:.3f}"
        lines.append(f"| {row['title']} | {len(row['seeds'])} | {fmt(row['miou'])} | "
                     f"{fmt(row['of_target_only'], 0)} | {fmt(row['of_long_target_only'], 0)} "
                     f"| {labelled} |")
    return lines


def markdown(title: str, table: Table, rows: list[dict]) -> str:
    """The report's Markdown."""
    lines = [f"# {title}", "", CELLS_INTRO, "", *cell_table(rows)]
    paired = paired_rows(table)
    if paired:
        lines += ["", "Paired differences (points, seed by seed):", "",
                  "| difference | seeds | mean [95% interval] | resolved |", "|---|---|---|---|"]
        lines += [f"| {name} | {v.n} | {fmt(v)} | {'yes' if v.excludes_zero else 'no'} |"
                  for name, v in paired]
    budgets = budget_rows(table)
    if budgets:
        lines += ["", "Voxels per scan, and % of points labelled, to reach a share of "
                  "Target-only (interpolated in log budget between the budgets run):", "",
                  "| cell | seeds | " + " | ".join(f"{level:.0f}%: voxels/scan | points %"
                                                   for level in LEVELS) + " |",
                  "|---|---|" + "---|---|" * len(LEVELS)]
        for row in budgets:
            cells = [fmt(v, 0) + (f" ({missed} never)" if missed else "") + " | "
                     + fmt(row.points[level], 3) for level, (v, missed) in row.budgets.items()]
            lines.append(f"| {row.title} | {row.seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_cells(rows: list[dict], path: Path, title: str) -> None:
    """A bar per cell: its mean val mIoU with the 95% interval as a whisker."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    rows = [row for row in rows if row["miou"] is not None]
    means = [row["miou"].mean for row in rows]
    errors = [[m - (row["miou"].low if row["miou"].n > 1 else m) for m, row in zip(means, rows)],
              [(row["miou"].high if row["miou"].n > 1 else m) - m for m, row in zip(means, rows)]]
    fig, ax = plt.subplots(figsize=(max(4.0, 0.6 * len(rows) + 1.5), 3.6))
    ax.bar(range(len(rows)), means, yerr=errors, capsize=3, color="#4c72b0")
    ax.set_xticks(range(len(rows)), [row["title"] for row in rows], rotation=45, ha="right")
    ax.set_ylabel("val mIoU (%)")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _budget_plain(row: BudgetRow) -> dict:
    return {"cell": row.title, "seeds": row.seeds,
            "levels": {f"{level:.0f}": {"voxels_per_scan": _json(budget), "never": never,
                                         "points_percent": _json(row.points[level])}
                       for level, (budget, never) in row.budgets.items()}}


def _plain(row: dict) -> dict:
    return {k: _json(v) for k, v in row.items()}


def _json(value):
    """An :class:`Interval` as plain data; anything else as it is."""
    return value.to_dict() if isinstance(value, Interval) else value
