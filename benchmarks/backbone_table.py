"""The paper's Table 4 at CPU scale, the backbones section of the claims report: AL with
MinkUNet, SalsaNext and PolarNet at 10 voxels per scan, each against its own Target-only of
equal steps; the claims it tests, its per-class IoU laid out as the paper's table, and the
voxels per scan each backbone needs for 85% of its Target-only.

The paper (Table 4 and its text): VCD beats Random with every backbone, the range-view and
BEV backbones gain less from the labels than the voxel one, and need about twice its budget
to reach 85% of full supervision.
"""

from __future__ import annotations

import math

from benchmarks.claims import MEASURE, Claim, ordering
from pcal.experiments.cells import Cell
from pcal.experiments.report import share_by_seed
from pcal.experiments.results import (
    Table,
    budget_interval,
    difference,
    fmt,
    interval,
    mious,
    share,
)
from pcal.nn import MODELS
from pcal.stats import Interval

#: The backbones (the Table 4 stages' scales), the voxel one first; each is named by its
#: network's class, as the paper names it.
BACKBONES = ("minkunet", "salsanext", "polarnet")
VOXEL_BACKBONE = "minkunet"
REFERENCE, BUDGET, LEVEL = "target-only", 10, 85.0
VCD, RANDOM = f"al-vcd@{BUDGET}", f"al-random@{BUDGET}"
#: AL-VCD at twice the budget: the paper's range / BEV backbones need about this for 85%.
VCD_DOUBLE = f"al-vcd@{2 * BUDGET}"
#: The rows of the per-class table, in the paper's order.
ROWS = (REFERENCE, RANDOM, VCD, VCD_DOUBLE)
README_START, README_END = "<!-- table 4: start -->", "<!-- table 4: end -->"


def backbone_tables(tables: dict[str, Table]) -> dict[str, tuple[str, Table]]:
    """backbone scale -> (task, its results by cell), for the scales that are backbones."""
    found = {}
    for key, table in tables.items():
        scale, slug = key.split("/")
        if scale in BACKBONES:
            found[scale] = (slug.replace("-", "->", 1), table)
    return dict(sorted(found.items(), key=lambda item: BACKBONES.index(item[0])))


def title(model: str) -> str:
    """The network as the paper names it (its class: ``SalsaNext``)."""
    return MODELS[model][1]


def vcd_share(table: Table) -> dict[int, float]:
    """seed -> AL-VCD at :data:`BUDGET` as % of Target-only."""
    return share_by_seed(mious(table, VCD), mious(table, REFERENCE))


def budget_for_level(table: Table) -> tuple[Interval | None, int, int]:
    """The voxels per scan at which AL-VCD reaches :data:`LEVEL` % of Target-only
    (interpolated in log budget between the budgets run; the lowest budget where it is
    already there), the seeds that never do within the budgets run, and the largest."""
    curves: dict[int, dict[int, float]] = {}
    for name in table:
        cell = Cell.parse(name)
        if (cell.setting, cell.strategy, cell.variant) == ("al", "vcd", None):
            for seed, value in share_by_seed(mious(table, name),
                                             mious(table, REFERENCE)).items():
                curves.setdefault(seed, {})[cell.budget] = value
    value, missed = budget_interval(curves, LEVEL)
    largest = max((b for c in curves.values() for b in c), default=BUDGET)
    return value, missed, largest


def backbone_claims(tables: dict[str, Table]) -> list[Claim]:
    """Per backbone, VCD above Random; per range / BEV backbone, the voxel backbone's share of
    its Target-only above this one's; per backbone, the budget for 85% (a measure)."""
    found = []
    backbones = backbone_tables(tables)
    voxel = backbones.get(VOXEL_BACKBONE, (None, {}))[1]
    for scale, (task, table) in backbones.items():
        where = f"{task} ({title(scale)})"
        gain = difference(mious(table, VCD), mious(table, RANDOM))
        found.append(Claim(f"VCD above Random, AL, {BUDGET} voxels/scan (points)", where,
                           "> 0", gain, ordering(gain)))
        if scale != VOXEL_BACKBONE:
            lead = difference(vcd_share(voxel), vcd_share(table))
            found.append(Claim(f"AL-VCD@{BUDGET} % of Target-only: {title(VOXEL_BACKBONE)}"
                               " minus this backbone (points of %)", where, "> 0", lead,
                               ordering(lead)))
        value, missed, largest = budget_for_level(table)
        found.append(Claim(f"AL-VCD voxels per scan for {LEVEL:.0f}% of Target-only"
                           + _missed(missed, largest),
                           where, "range / BEV about 2x the voxel backbone's", value, MEASURE))
    return found


def class_table(tables: dict[str, Table]) -> str:
    """IoU per class (%, the mean over seeds) of each backbone's Table 4 cells, a column per
    class and mIoU last, as the paper's Table 4; "-" where no run recorded it."""
    backbones = backbone_tables(tables)
    classes = next((list(r.class_iou) for _, table in backbones.values()
                    for cell in table.values() for r in cell.values() if r.class_iou), [])
    if not classes:
        return ""
    lines = ["| backbone | cell | seeds | " + " | ".join(classes) + " | mIoU |",
             "|---|---|---|" + "---|" * (len(classes) + 1)]
    for scale, (_, table) in backbones.items():
        for name in ROWS:
            runs = [r for r in table.get(name, {}).values() if r.class_iou]
            if not runs:
                continue
            row = [_mean([r.class_iou.get(c) for r in runs]) for c in classes]
            miou = _mean([r.val_miou for r in runs])
            lines.append(f"| {title(scale)} | {Cell.parse(name).title} | {len(runs)} | "
                         + " | ".join(row) + f" | {miou} |")
    return "\n".join(lines) + "\n"


def summary(tables: dict[str, Table]) -> str:
    """A row per backbone: Target-only, AL-Random and AL-VCD at :data:`BUDGET` (val mIoU %),
    AL-VCD at that budget and at twice it as % of Target-only, VCD - Random, and the budget
    for 85% of Target-only."""
    lines = [f"| backbone | Target-only | AL-Random@{BUDGET} | AL-VCD@{BUDGET} | AL-VCD@{BUDGET} "
             f"% of Target-only | AL-VCD@{2 * BUDGET} % of Target-only | VCD - Random | "
             f"voxels/scan for {LEVEL:.0f}% |",
             "|---|---|---|---|---|---|---|---|"]
    for scale, (_, table) in backbone_tables(tables).items():
        value, missed, largest = budget_for_level(table)
        budget = fmt(value, 0) + _missed(missed, largest)
        reference, random, vcd = (mious(table, c) for c in (REFERENCE, RANDOM, VCD))
        lines.append(" | ".join([
            f"| {title(scale)}", fmt(interval(reference)), fmt(interval(random)),
            fmt(interval(vcd)), fmt(share(vcd, reference), 0),
            fmt(share(mious(table, VCD_DOUBLE), reference), 0),
            fmt(difference(vcd, random)), budget]) + " |")
    return "\n".join(lines) + "\n"


def _missed(seeds: int, largest: int) -> str:
    """How many seeds do not reach the level within the largest budget run."""
    if not seeds:
        return ""
    return f" ({seeds} seed{'s' if seeds > 1 else ''} not within {largest})"


def _mean(values: list[float | None]) -> str:
    known = [v for v in values if v is not None and math.isfinite(v)]
    return f"{100 * sum(known) / len(known):.1f}" if known else "-"
