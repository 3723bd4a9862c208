"""The label-efficiency campaign's claims table: each of the paper's claims, the paper's
figure, pcal's figure with its 95% interval over paired seeds, and a verdict; as Markdown and
JSON, and copied into the README between its markers.

Verdicts: an ordering claim ("A above B") is *reproduced* where the paired interval of A - B
lies above 0, *not reproduced* where it lies below, *inconclusive* where it holds 0 (or one
seed gives no interval). A share claim is reproduced where its interval lies at or above the
low end of the paper's range, not reproduced where it lies below, inconclusive where it holds
it. A budget claim is reproduced where the
interval of the budget that reaches 90% of Target-only lies at or below the paper's 5 voxels
per scan (every seed there at 5) or its 0.1% of the points (1000x fewer labels), not
reproduced where it lies above, inconclusive where it holds the paper's figure or fewer than
two seeds reach 90% within the budgets run.
"""

from __future__ import annotations

import json
import textwrap
from collections import Counter
from pathlib import Path

from benchmarks import backbone_table
from benchmarks.claims import MEASURE, NOT_RUN, Claim, ordering, reaches
from pcal.experiments.cells import BUDGET, Cell
from pcal.experiments.report import CELLS_INTRO, budget_rows, cell_rows, cell_table, share_by_seed
from pcal.experiments.results import (
    RunResult,
    Table,
    by_cell,
    difference,
    gain_of_longer,
    mious,
    start_mious,
)
from pcal.experiments.simulated import SIMULATED_TASKS
from pcal.fileio import atomic_write_text
from pcal.stats import Interval

_TASKS = {task.replace("->", "-"): task for task in SIMULATED_TASKS}

README_START, README_END = "<!-- label-efficiency claims: start -->", \
    "<!-- label-efficiency claims: end -->"
#: The paper's Table 1: VCD with 5 voxels per scan as % of fully supervised.
PAPER_SHARE = (79.0, 98.0)
PAPER_BUDGET = 5
#: "Near full supervision with 1000x fewer annotations": % of the points labelled.
PAPER_POINTS = 0.1
#: What the report says of the protocol (``benchmarks/label_efficiency.py`` sets it).
PROTOCOL = """Protocol: the simulator's four tasks, 48 target train and 16 val scans each (the
many-scans rows: 480 and 120), MinkUNet on the official recipe at CPU scale, 3 paired seeds. Every
active cell trains as many optimizer steps as the Target-only run it is a percentage of (50
epochs, rounds at epochs 0, 3, 6, 9, 12, as the official schedule); a second Target-only of
twice the steps measures how far that one is from converged. ASFDA and ADA fine-tune the
Source-only model at a tenth of the official rule's peak learning rate, a value fixed before the
runs and not tuned on val: the source model ends its own schedule at 0.1% of its peak, and
re-warming it to the from-scratch peak on a few hundred labelled voxels undoes what it learnt
(the earlier protocol's first fine-tuning epoch lost a median 16-18 points); a tenth is the
usual factor for fine-tuning a trained network. The official rule is the `+official-lr`
ablation, and a third and three times the factor are the sensitivity rows."""


def task_name(key: str) -> str:
    """A task folder's name in the tables: ``many/synthetic-kitti64`` -> ``synthetic->kitti64
    (many)``, the base scale without its name."""
    sizes, slug = key.split("/")
    return _TASKS.get(slug, slug) + ("" if sizes == "base" else f" ({sizes})")


def task_tables(tables: dict[str, Table]) -> dict[str, Table]:
    """The task folders outside Table 4's backbone stages (those have their own section)."""
    return {key: table for key, table in tables.items()
            if key.split("/")[0] not in backbone_table.BACKBONES}


def load_tables(results: Path) -> dict[str, Table]:
    """task folder (e.g. ``base/synthetic-kitti64``) -> its results by cell."""
    tables: dict[str, list[RunResult]] = {}
    for path in sorted(results.glob("*/*/*/seed*.json")):
        key = f"{path.parents[2].name}/{path.parents[1].name}"
        tables.setdefault(key, []).append(RunResult.read(path))
    return {key: by_cell(rows) for key, rows in tables.items()}


def claims_of(task: str, table: Table) -> list[Claim]:
    """The claims one task's results test."""
    def diff(a: str, b: str) -> Interval | None:
        return difference(mious(table, a), mious(table, b))

    rows = {row["cell"]: row for row in cell_rows(table)}
    # ASFDA against the very model it started from (its recorded start), not the Source-only
    # result file, which a fresh checkout may have made again since
    above_start = difference(mious(table, "asfda-vcd"), start_mious(table, "asfda-vcd"))
    found = [Claim("ASFDA above Source-only (VCD, points)", task, "> 0", above_start,
                   ordering(above_start))]
    for a, b, claim in (("ada-vcd", "asfda-vcd", "ADA above ASFDA"),
                        ("asfda-vcd", "al-vcd", "ASFDA above AL")):
        value = diff(a, b)
        found.append(Claim(f"{claim} (VCD, points)", task, "> 0", value, ordering(value)))
    # at 5 voxels per scan always; at a budget curve's others where both strategies ran them
    for budget in sorted({BUDGET} | {c.budget for c in map(Cell.parse, table) if c.strategy}):
        for setting in ("al", "asfda", "ada"):
            value = diff(*(Cell(setting, strategy, budget).name for strategy in ("vcd", "random")))
            if budget == BUDGET or value is not None:
                found.append(Claim(f"VCD above Random, {setting.upper()}, {budget} voxels/scan "
                                   "(points)", task, "> 0", value, ordering(value)))
    for setting in ("al", "asfda", "ada"):
        value = rows.get(f"{setting}-vcd", {}).get("of_target_only")
        found.append(Claim(f"{setting.upper()}-VCD, % of Target-only (equal steps)", task,
                           f"{PAPER_SHARE[0]:.0f}-{PAPER_SHARE[1]:.0f}%", value,
                           reaches(value, PAPER_SHARE[0])))
    return found


def budget_claims(task: str, table: Table) -> list[Claim]:
    """Per setting and strategy with a curve: the voxels per scan and the % of points
    labelled that reach 90% of Target-only."""
    found = []
    for row in budget_rows(table):
        (budget, missed), points = row.budgets[90.0], row.points[90.0]
        found.append(Claim(f"voxels per scan for 90% of Target-only, {row.title}", task,
                           f"{PAPER_BUDGET}", budget, within(budget, PAPER_BUDGET, missed)))
        found.append(Claim(f"% of points labelled for 90% of Target-only, {row.title}", task,
                           f"{PAPER_POINTS} (1000x fewer)", points,
                           within(points, PAPER_POINTS, missed), digits=3))
    return found


def within(value: Interval | None, paper: float, missed: int) -> str:
    """A budget claim's verdict: whether the interval of the budget that reaches 90% lies at
    or below the paper's figure; with how many seeds never reach it within the budgets run."""
    never = f"{missed} seed{'s' * (missed > 1)} never" if missed else ""
    if value is None or value.n < 2:
        return "inconclusive (fewer than two seeds reach 90%" + (f"; {never})" if never else ")")
    verdict = ("reproduced" if value.high <= paper else "not reproduced" if value.low > paper
               else "inconclusive")
    return f"{verdict} ({never})" if never else verdict


def protocol_rows(task: str, table: Table) -> list[Claim]:
    """What the protocol's choices do: the longer Target-only's gain (how far the equal-step
    run is from converged) and the fine-tuning rate against the official rule."""
    found = []
    gain = gain_of_longer(table, "target-only", "target-only+long")
    if gain is not None:
        found.append(Claim("Target-only: 2x steps minus equal steps (points)", task, "-",
                           gain, MEASURE))
    for setting in ("asfda", "ada"):
        value = difference(mious(table, f"{setting}-vcd"),
                           mious(table, f"{setting}-vcd+official-lr"))
        if value is not None:
            found.append(Claim(f"{setting.upper()}-VCD: fine-tuning rate minus the official "
                               "rule (points)", task, "-", value, MEASURE))
    for variant, factor in (("lr-low", "a third"), ("lr-high", "three times")):
        value = difference(mious(table, f"asfda-vcd+{variant}"), mious(table, "asfda-vcd"))
        if value is not None:
            found.append(Claim(f"ASFDA-VCD: {factor} the fine-tuning rate minus it (points)",
                               task, "-", value, MEASURE))
    return found


def many_scans_claims(tables: dict[str, Table]) -> list[Claim]:
    """Whether a setting's VCD reaches a larger share of Target-only with 480 target scans
    than with 48 at the same scale and budget per scan, seed by seed."""
    found = []
    for key in tables:
        scale, slug = key.split("/")
        reference = tables.get(f"{scale}-48/{slug}")
        if scale != "many" or reference is None:
            continue
        many = tables[key]
        for setting in ("al", "asfda", "ada"):
            shares = [share_by_seed(mious(t, f"{setting}-vcd"), mious(t, "target-only"))
                      for t in (many, reference)]
            value = difference(*shares)
            found.append(Claim(f"{setting.upper()}-VCD % of Target-only: 480 minus 48 target "
                               "scans (points of %)", _TASKS.get(slug, slug), "> 0", value,
                               ordering(value)))
    return found


def write_claims(results: Path, readme: Path | None = None,
                 planned: tuple[str, ...] = ()) -> list[Claim]:
    """Write ``RESULTS.md`` and ``RESULTS.json`` (beside the folder ``results``) from its
    result files, with rows "not run yet" for the ``planned`` task folders (``base/TASK``)
    that have none; with ``readme``, replace its claims section by the table's claims."""
    found = load_tables(results)
    tables = {key: found.get(key, {}) for key in dict.fromkeys([*planned, *found])}
    claims = []
    for key, table in task_tables(tables).items():
        task = task_name(key)
        claims += [*claims_of(task, table), *budget_claims(task, table),
                   *protocol_rows(task, table)]
    claims += many_scans_claims(found)
    in_readme = [c for c in claims if c.verdict != MEASURE]  # Table 4 has its own block
    claims += backbone_table.backbone_claims(tables)
    table_md = markdown(claims)
    atomic_write_text(results.with_suffix(".json"),
                      json.dumps([c.to_dict() for c in claims], indent=1))
    runs = [r for table in found.values() for cell in table.values() for r in cell.values()]
    hours = sum(r.seconds * max(r.threads or [1]) for r in runs) / 3600
    paths = Counter(r.machine.get("sparse_conv", "pure torch") for r in runs)
    atomic_write_text(results.with_suffix(".md"), "# Label efficiency: the paper's claims\n\n"
                      + PROTOCOL + "\n\n" + (__doc__ or "").split("\n\n", 1)[1] + "\n"
                      + f"{len(runs)} runs finished, {hours:.1f} core-hours; the sparse "
                      "convolution: " + ", ".join(f"{n} runs {p}" for p, n in paths.items())
                      + " (the paths agree within float32 rounding).\n\n"
                      + verdict_summary(claims) + "\n" + start_models_note(found) + table_md
                      + cells_section(found) + backbone_section(tables))
    if readme is not None:  # the claims, a column per task; the measures stay in the report
        copy_into_readme(readme, verdict_summary(in_readme) + "\n" + by_task(in_readme),
                         README_START, README_END)
        if backbone_table.backbone_tables(tables):
            copy_into_readme(readme, backbone_table.summary(tables),
                             backbone_table.README_START, backbone_table.README_END)
    return claims


def verdict_summary(claims: list[Claim]) -> str:
    """A paragraph that counts the verdicts of the claims with runs (a claim on one task
    counts once) and names the claims reproduced and not reproduced, each with on how many of
    the tasks that ran it."""
    tested = [c for c in claims if c.verdict not in (NOT_RUN, MEASURE)]
    if not tested:
        return "No claim has its runs yet.\n"
    kinds = [(_short(c.claim), c.verdict.split(" (")[0]) for c in tested]
    verdicts = Counter(kind for _, kind in kinds)
    ran = Counter(claim for claim, _ in kinds)
    text = (f"Of {len(tested)} tests (a claim on one task), at this scale: reproduced "
            f"{verdicts['reproduced']}, not reproduced {verdicts['not reproduced']}, "
            f"inconclusive {verdicts['inconclusive']} (the 95% interval holds the threshold, or "
            "too few seeds give one).")
    for verdict, counted in (("reproduced", "on k of the n tasks that ran it"),
                             ("not reproduced", "k of n")):
        held = Counter(claim for claim, kind in kinds if kind == verdict)
        named = [f"{claim} ({held[claim]} of {n})" for claim, n in ran.items() if held[claim]]
        if named:
            text += f" {verdict.capitalize()} ({counted}): " + "; ".join(named) + "."
    return textwrap.fill(text, 95, break_on_hyphens=False) + "\n"


def _short(claim: str) -> str:
    """A claim's name without its unit, as the summary names it."""
    return claim.rsplit(" (", 1)[0]


def start_models_note(tables: dict[str, Table]) -> str:
    """A paragraph naming each task and seed whose ASFDA / ADA runs started from Source-only
    models of different val mIoU (its run folder lost and the model made again between
    them), so that their paired rows compare runs from two start models; "" where none."""
    mixed = []
    for key, table in tables.items():
        for seed in sorted({s for cell in table.values() for s in cell}):
            starts = sorted({round(100 * r.start_miou, 1) for cell in table.values()
                             if (r := cell.get(seed)) is not None and r.start_miou is not None})
            if len(starts) > 1:
                mixed.append(f"{key} seed {seed} ({' and '.join(map(str, starts))})")
    if not mixed:
        return ""
    return ("Start models: the ASFDA / ADA runs of " + "; ".join(mixed) + " started from "
            "Source-only models of these val mIoU (its run folder was lost and the model made "
            "again between them), so their paired rows at that seed compare two start "
            "models.\n\n")


def cells_section(tables: dict[str, Table]) -> str:
    """The report's section of every cell of each task (Table 4's have their own): its mIoU
    and % of the equal-step Target-only and of the one twice as long."""
    parts = [f"\n## The cells, task by task\n\n{CELLS_INTRO}\n"]
    parts += [f"\n### {task_name(key)}\n\n" + "\n".join(cell_table(cell_rows(table))) + "\n"
              for key, table in task_tables(tables).items()]
    return "".join(parts) if len(parts) > 1 else ""


def backbone_section(tables: dict[str, Table]) -> str:
    """The report's Table 4 section: the summary and the per-class IoU (none where the
    campaign plans no backbone stage)."""
    if not backbone_table.backbone_tables(tables):
        return ""
    claim = (backbone_table.__doc__ or "").split("\n\n")[1].strip()
    return ("\n## Table 4: the backbones\n\n" + claim + "\n\n" + backbone_table.summary(tables)
            + "\nIoU per class (%, the mean over seeds):\n\n"
            + (backbone_table.class_table(tables) or "(no run yet)\n"))


def by_task(claims: list[Claim]) -> str:
    """The claims as a table with a row per claim and a column per task, each cell the
    figure and its verdict."""
    tasks = list(dict.fromkeys(c.task for c in claims))
    rows: dict[str, dict] = {}
    for c in claims:
        row = rows.setdefault(c.claim, {"paper": c.paper})
        row[c.task] = "-" if c.verdict == NOT_RUN else f"{c.figure}: {c.verdict}"
    lines = ["| claim | paper | " + " | ".join(tasks) + " |",
             "|---|---|" + "---|" * len(tasks)]
    lines += [f"| {claim} | {row['paper']} | " + " | ".join(row.get(t, "-") for t in tasks)
              + " |" for claim, row in rows.items()]
    return "\n".join(lines) + "\n"


def markdown(claims: list[Claim]) -> str:
    lines = ["| claim | task | paper | pcal [95% interval] | verdict |",
             "|---|---|---|---|---|"]
    lines += [f"| {c.claim} | {c.task} | {c.paper} | {c.figure} | {c.verdict} |"
              for c in claims]
    return "\n".join(lines) + "\n"


def copy_into_readme(readme: Path, table_md: str, start_marker: str, end_marker: str) -> None:
    """Replace the text between the README's markers by ``table_md``."""
    text = readme.read_text()
    start, end = text.index(start_marker) + len(start_marker), text.index(end_marker)
    atomic_write_text(readme, text[:start] + "\n" + table_md + text[end:])
