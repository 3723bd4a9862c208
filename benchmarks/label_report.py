"""The label-efficiency report from its result files: the paper's table (val mIoU with 95%
intervals over seeds and % of Target-only), paired differences VCD - Random / Entropy / Margin
per setting, the budget curve from separate runs, the ablations, and whether the supervised
cells' curves are flat at the end; as JSON, Markdown and PNG plots.
"""

from __future__ import annotations

import json
import statistics
from collections import defaultdict
from itertools import combinations
from pathlib import Path

import numpy as np

from benchmarks.label_efficiency import Cell, planned_epochs
from pcal.experiments import BUDGET, SIMULATED_TASKS, Scale
from pcal.fileio import atomic_write_text
from pcal.stats import Interval, mean_interval, paired_difference

SETTINGS = ("AL", "ASFDA", "ADA")
SUPERVISED = ("Source-only", "Target-only")
BASELINES = ("random", "entropy", "margin")
#: A val curve is flat at the end (no longer climbing) where the least-squares line through
#: its last fifth of epochs rises by at most this many mIoU points across that fifth.
FLAT_POINTS = 1.0


def load(results: Path) -> list[dict]:
    """Every cell result under ``results`` (``TASK/CELL/seedN.json``)."""
    return [json.loads(p.read_text()) for p in sorted(results.glob("*/*/seed*.json"))]


def by_cell(rows: list[dict]) -> dict[str, dict[str, dict[int, dict]]]:
    """task (in the paper's order) -> cell name -> seed -> result."""
    tasks = list(SIMULATED_TASKS)
    table: dict = defaultdict(lambda: defaultdict(dict))
    for row in sorted(rows, key=lambda r: tasks.index(r["task"])):
        table[row["task"]][row["cell"]][row["seed"]] = row
    return table


def miou_of(cells: dict[int, dict], key: str = "val_miou") -> dict[int, float]:
    """seed -> ``key`` (the runs that have it)."""
    return {s: r[key] for s, r in cells.items() if r.get(key) is not None}


def share_of_target(cell: dict[int, float], target: dict[int, float]) -> Interval | None:
    """% of Target-only, seed by seed (both cells of the same seed), as an interval."""
    seeds = [s for s in cell if target.get(s)]
    return mean_interval([100 * cell[s] / target[s] for s in seeds]) if seeds else None


def _last_fifth_points(curve: list[float | None]) -> np.ndarray | None:
    """The last fifth of the epochs' val mIoU, in points; None under 10 epochs."""
    values = [v for v in curve if v is not None]
    fifth = len(values) // 5
    return None if fifth < 2 else 100 * np.asarray(values[-fifth:], dtype=np.float64)


def last_fifth_trend(curve: list[float | None]) -> tuple[float, float | None] | None:
    """How many val mIoU points the least-squares line through the last fifth of the epochs
    rises from its first epoch to its last, and that rise's standard error (from the scatter
    about the line: how much rise epoch-to-epoch noise alone makes; None where two epochs
    leave no scatter to measure); None under 10 epochs."""
    y = _last_fifth_points(curve)
    if y is None:
        return None
    fifth = len(y)
    x = np.arange(fifth, dtype=np.float64) - (fifth - 1) / 2
    y = y - y.mean()
    slope = float(x @ y / (x @ x))
    rise = slope * (fifth - 1)
    if fifth == 2:
        return rise, None
    residuals = y - slope * x
    scatter = float(residuals @ residuals) / (fifth - 2)
    return rise, (scatter / float(x @ x)) ** 0.5 * (fifth - 1)


def last_fifth_robust_rise(curve: list[float | None]) -> float | None:
    """The rise across the last fifth of the epochs of its Theil-Sen line (slope: the median
    of the slopes between every two of its epochs), which a few single-epoch dips cannot
    tilt as they tilt the least-squares line of :func:`last_fifth_trend`; None under 10
    epochs."""
    y = _last_fifth_points(curve)
    if y is None:
        return None
    first, second = np.triu_indices(len(y), k=1)
    slopes = (y[second] - y[first]) / (second - first)
    return float(np.median(slopes)) * (len(y) - 1)


def last_fifths(curve: list[float | None]) -> tuple[float, float] | None:
    """Means of a per-epoch curve over the fifth of the epochs before the last, and the last."""
    values = [v for v in curve if v is not None]
    fifth = max(1, len(values) // 5)
    if len(values) < 2 * fifth:
        return None
    return statistics.fmean(values[-2 * fifth:-fifth]), statistics.fmean(values[-fifth:])


def last_fifth_change(curve: list[float | None]) -> float | None:
    """Mean val mIoU (points) over the last fifth of the epochs minus over the fifth before."""
    means = last_fifths(curve)
    return None if means is None else 100 * (means[1] - means[0])


def last_fifth_loss_change(curve: list[float | None]) -> float | None:
    """The training loss's relative change (%) from the fifth before the last to the last:
    whether a run converged on what it trains on (Source-only: its source)."""
    means = last_fifths(curve)
    return None if means is None or not means[0] else 100 * (means[1] - means[0]) / means[0]


def own_seconds(row: dict) -> float | None:
    """A run's wall time over all its invocations (results written before that was kept:
    the last invocation's; None where a result has neither)."""
    return row.get("seconds", row.get("seconds_this_invocation"))


def run_seconds(row: dict) -> float:
    """:func:`own_seconds` and the Source-only model an ASFDA / ADA cell trained again first."""
    return (own_seconds(row) or 0.0) + (row.get("start_model") or {}).get("seconds", 0.0)


def run_kind(name: str) -> str:
    """The kind of run a cell is (Source-only, Target-only, AL, ASFDA, ADA), by its name."""
    base = name.split(" ")[0]
    return base if base.endswith("-only") else base.split("-")[0]


def run_minutes(cells: dict[str, dict[int, dict]]) -> dict[str, dict]:
    """Kind of run (:func:`run_kind`) -> the median of its runs' own wall minutes
    (:func:`own_seconds`) and how many runs have one, over the main table's cells."""
    minutes: dict = defaultdict(list)
    for name, runs in cells.items():
        if " " not in name:
            seconds = (own_seconds(r) for r in runs.values())
            minutes[run_kind(name)] += [t / 60 for t in seconds if t is not None]
    return {kind: {"median": statistics.median(minutes[kind]), "runs": len(minutes[kind])}
            for kind in (*SUPERVISED, *SETTINGS) if minutes.get(kind)}


def differences(cells: dict[str, dict[int, dict]]) -> dict[str, dict[str, Interval]]:
    """setting -> ``VCD - Strategy`` -> the paired interval (points), where both cells ran
    from the same start model (:func:`paired`)."""
    out: dict = {}
    for setting in SETTINGS:
        for other in BASELINES:
            diff = paired(cells, f"{setting}-vcd", f"{setting}-{other}")
            if diff is not None:
                out.setdefault(setting, {})[f"VCD - {other.capitalize()}"] = diff
    return out


def paired(cells: dict[str, dict[int, dict]], a: str, b: str) -> Interval | None:
    """``a - b`` (val mIoU points) seed by seed over the seeds where both ran and the two
    runs are comparable (:func:`comparable`); None where no seed is left."""
    runs_a, runs_b = cells.get(a, {}), cells.get(b, {})
    seeds = [s for s in set(miou_of(runs_a)) & set(miou_of(runs_b))
             if comparable(runs_a[s], runs_b[s], cells)]
    if not seeds:
        return None
    return paired_difference({s: 100 * runs_a[s]["val_miou"] for s in seeds},
                             {s: 100 * runs_b[s]["val_miou"] for s in seeds})


def comparable(a: dict, b: dict, cells: dict[str, dict[int, dict]]) -> bool:
    """Whether two runs of one seed may be paired: they ran on the same CPU (one CPU model
    against another moves a run by as much as the strategies differ: the result files name
    it, and two unnamed ones count as one) and, where both start from the same Source-only
    run, from the same model (:func:`start_of`)."""
    return (a.get("cpu") == b.get("cpu")
            and same_start(start_of(a, cells), start_of(b, cells)))


def cpus_by_seed(cells: dict[str, dict[int, dict]]) -> dict[int, dict[str, int]]:
    """seed -> CPU model ('not recorded' for results from before it was kept) -> runs."""
    out: dict = defaultdict(lambda: defaultdict(int))
    for runs in cells.values():
        for seed, r in runs.items():
            out[seed][r.get("cpu") or "not recorded"] += 1
    return {seed: dict(out[seed]) for seed in sorted(out)}


def start_of(row: dict, cells: dict[str, dict[int, dict]]) -> tuple[str, float | None] | None:
    """The Source-only run an ASFDA / ADA run started from (its folder name) and that model's
    val mIoU (results from before that was kept: the recorded run's, the model they were
    trained from); None for a run from scratch."""
    init = row.get("config", {}).get("model", {}).get("init")
    if not init:
        return None
    source = Path(init).parent.name
    given = row.get("start_model")
    return source, given["val_miou"] if given else recorded_miou(cells, source, row["seed"])


def recorded_miou(cells: dict[str, dict[int, dict]], source: str, seed: int) -> float | None:
    """The recorded val mIoU of the Source-only cell whose run folder is ``source``."""
    runs = next((runs for name, runs in cells.items() if Cell(name).slug == source), {})
    return runs.get(seed, {}).get("val_miou")


def same_start(a: tuple | None, b: tuple | None) -> bool:
    """Whether two runs may be paired: not both trained from one Source-only run's model
    when that run was trained again in between (another CPU gives another model)."""
    return a is None or b is None or a[0] != b[0] or a[1] == b[1]


def budget_curve(cells: dict[str, dict[int, dict]], base: str,
                 budgets: tuple[int, ...] = (1, 2, 3, BUDGET)) -> dict[int, Interval]:
    """budget -> val mIoU % interval over seeds, from the separate runs ``BASE bN`` (and the
    main cell ``BASE`` at the full budget), over the seeds that ran every budget that has run
    with runs comparable to each other (:func:`comparable`), so that each point averages the
    same seeds while the runs are incomplete."""
    rows = {b: cells.get(base if b == BUDGET else f"{base} b{b}", {}) for b in budgets}
    runs = {b: miou_of(r) for b, r in rows.items() if miou_of(r)}
    seeds = sorted(s for s in set.intersection(*(set(r) for r in runs.values()))
                   if all(comparable(rows[a][s], rows[b][s], cells)
                          for a, b in combinations(runs, 2))) if runs else []
    if not seeds:
        return {}
    return {b: mean_interval([100 * r[s] for s in seeds]) for b, r in runs.items()}


def ablations(cells: dict[str, dict[int, dict]], bases: tuple[str, ...],
              variants: tuple[str, ...]) -> dict[str, dict[str, Interval]]:
    """base cell -> ``variant - official`` paired interval (points), where both ran
    (:func:`paired`)."""
    out: dict = {}
    for base in bases:
        for variant in variants:
            diff = paired(cells, f"{base} {variant}", base)
            if diff is not None:
                out.setdefault(base, {})[variant] = diff
    return out


def start_models(cells: dict[str, dict[int, dict]]) -> dict[int, dict[str, dict]]:
    """seed -> Source-only run (folder name) -> its recorded val mIoU % and, for each ASFDA /
    ADA cell of the seed that started from it, that of the model it started from (None: not
    recorded, a result from before that was kept); they differ where the Source-only was
    trained again on another CPU."""
    out: dict = {}
    for name, runs in sorted(cells.items(), key=lambda x: _row_order(x[0])):
        for seed, r in runs.items():
            start = start_of(r, cells)
            if start is not None:
                entry = out.setdefault(seed, {}).setdefault(start[0], {
                    "recorded": _opt_pct(recorded_miou(cells, start[0], seed)), "cells": {}})
                entry["cells"][name] = _opt_pct(r.get("start_model") and start[1])
    return dict(sorted(out.items()))


def replaced(row: dict) -> dict:
    """What a rerun on a schedule of another length replaced: the old run's epochs, val and
    real-scan mIoU %, and rise across its last fifth (:func:`last_fifth_trend`)."""
    old = row["replaces"]
    trend = last_fifth_trend(old.get("curve") or [])
    return {"epochs": old["epochs"], "miou": _opt_pct(old["val_miou"]),
            "real_scan": _opt_pct(old.get("real_scan_miou")),
            "last_fifth_rise": None if trend is None else trend[0]}


def run_facts(row: dict) -> dict:
    """One supervised run's row in the report: its best val mIoU % and that epoch, its last
    fifth's Theil-Sen rise (:func:`last_fifth_robust_rise`), its wall minutes
    (:func:`own_seconds`), threads and CPU model."""
    scored = [(v, epoch) for epoch, v in enumerate(row["curve"], 1) if v is not None]
    best, best_epoch = max(scored, key=lambda s: s[0]) if scored else (None, None)
    seconds = own_seconds(row)
    return {"best": _opt_pct(best), "best_epoch": best_epoch,
            "robust_rise": last_fifth_robust_rise(row["curve"]),
            "minutes": None if seconds is None else seconds / 60,
            "threads": row.get("threads"), "cpu": row.get("cpu")}


def _opt_pct(value: float | None) -> float | None:
    return None if value is None else 100 * value


def summarize(rows: list[dict], variants: tuple[str, ...]) -> dict:
    """Everything the report shows, per task, from the result rows."""
    summary = {}
    for task, cells in by_cell(rows).items():
        target = miou_of(cells.get("Target-only", {}))
        table = {}
        for name, runs in cells.items():
            if " " in name:  # budget runs and ablations have their own sections
                continue
            values = miou_of(runs)
            real = miou_of(runs, "real_scan_miou")
            table[name] = {
                "seeds": sorted(values), "miou": _pct(mean_interval(list(values.values()))),
                "miou_by_seed": {s: 100 * v for s, v in values.items()},
                "of_target_only": _iv(share_of_target(values, target)),
                "real_scan": _pct(mean_interval(list(real.values()))) if real else None,
                "real_scan_by_seed": {s: 100 * v for s, v in real.items()},
            }
            trends = [last_fifth_trend(r["curve"]) for r in runs.values()]
            rises = [None if t is None else t[0] for t in trends]
            table[name]["run_seeds"] = list(runs)  # the order of the per-seed lists below
            table[name]["last_fifth_rise"] = rises
            table[name]["last_fifth_rise_error"] = [None if t is None else t[1] for t in trends]
            table[name]["flat"] = all(c is not None and c <= FLAT_POINTS for c in rises)
            table[name]["last_fifth_change"] = [last_fifth_change(r["curve"])
                                                for r in runs.values()]
            table[name]["last_fifth_loss_change"] = [
                last_fifth_loss_change(r.get("loss_curve", [])) for r in runs.values()]
            table[name]["epochs"] = {s: r.get("epochs") for s, r in runs.items()}
            table[name]["replaced"] = {s: replaced(r) for s, r in runs.items() if "replaces" in r}
            table[name]["imported"] = {s: r["imported_from"] for s, r in runs.items()
                                       if "imported_from" in r}
            if name in SUPERVISED:
                table[name]["runs"] = {s: run_facts(r) for s, r in runs.items()}
        summary[task] = {
            "wall": {"runs": sum(len(r) for r in cells.values()),
                     "seconds": sum(run_seconds(r) for c in cells.values() for r in c.values())},
            "minutes_per_run": run_minutes(cells),
            "table": table,
            "differences": {k: {n: iv.to_dict() for n, iv in d.items()}
                            for k, d in differences(cells).items()},
            "budget_curves": {base: {b: iv.to_dict() for b, iv in curve.items()}
                              for base in ("ASFDA-vcd", "ASFDA-random")
                              if any(f"{base} b" in n for n in cells)
                              and (curve := budget_curve(cells, base))},
            "ablations": {k: {n: iv.to_dict() for n, iv in d.items()}
                          for k, d in ablations(cells, ("AL-vcd", "ASFDA-vcd"),
                                                variants).items()},
            "start_models": start_models(cells),
            "cpus": cpus_by_seed(cells),
            "curves": {name: {s: r["curve"] for s, r in cells[name].items()}
                       for name in SUPERVISED if name in cells},
        }
    return summary


def _pct(iv: Interval) -> dict:
    """An interval of fractions in per cent."""
    return Interval(100 * iv.mean, 100 * iv.low, 100 * iv.high, iv.n, iv.level).to_dict()


def _iv(iv: Interval | None) -> dict | None:
    return None if iv is None else iv.to_dict()


def fmt(iv: dict | None, digits: int = 1) -> str:
    """'mean ± half-width' ('mean' alone for one seed)."""
    if iv is None:
        return "-"
    if iv["low"] is None:
        return f"{iv['mean']:.{digits}f}"
    return f"{iv['mean']:.{digits}f} ± {(iv['high'] - iv['low']) / 2:.{digits}f}"


def markdown(summary: dict, preset_name: str, preset: dict, command: str) -> str:
    """The report as Markdown: the paper's layout (rows: methods, columns: tasks)."""
    tasks = list(summary)
    lines = [f"# Label efficiency (`{preset_name}`)", "",
             f"Command: `{command}` (it skips the runs already done; `--tasks`, `--cells`, "
             "`--seeds` and `--minutes` run a part; each result file names its threads and "
             f"machine). Preset: {json.dumps(preset['scale'])}; "
             f"{preset['seeds']} seeds per cell ({preset['paired_seeds']} for the strategy cells "
             f"of synthetic->kitti64{_extra_seeds(preset)}). Target val mIoU %, mean ± "
             "half-width of the 95% Student-t interval over seeds (n seeds), and in brackets "
             "% of Target-only (seed by seed). Cells not run yet are '-'. "
             f"{_wall_time(summary)}", "",
             "| | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
    names = sorted({n for t in tasks for n in summary[t]["table"]}, key=_row_order)
    for name in names:
        cells = []
        for task in tasks:
            cell = summary[task]["table"].get(name)
            share = cell and cell["of_target_only"]
            cells.append("-" if cell is None else
                         f"{fmt(cell['miou'])} (n={cell['miou']['n']})"
                         + (f" [{fmt(share, 0)}%]" if share and name != "Target-only" else ""))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if earlier := _earlier_schedules(summary, Scale(**preset["scale"])):
        lines += ["", "Results of a schedule the preset has changed since (their cells run again, "
                  "and each new result keeps the old one's figures): " + earlier + "."]
    lines += ["", *_minutes_table(summary)]
    for task in tasks:
        s = summary[task]
        lines += ["", f"## {task}", ""]
        for name in SUPERVISED:
            cell = s["table"].get(name)
            if cell:
                losses = _per_seed(cell, ["-" if c is None else f"{c:+.1f}%"
                                          for c in cell["last_fifth_loss_change"]])
                flat = "flat" if cell["flat"] else "NOT flat"
                lines.append(f"- {name}: val mIoU across the last fifth of the epochs (its "
                             "least-squares line, ± its standard error) "
                             f"{_rises(cell)} points ({flat} at the end, threshold "
                             f"{FLAT_POINTS} point); "
                             "mean over the last fifth vs the fifth before "
                             f"{_points(cell, 'last_fifth_change')}; training loss {losses}")
                lines += [f"- {name} seed {seed}: a run outside the plan, imported from {source}"
                          for seed, source in sorted(cell["imported"].items())]
        active = sorted((n for n in s["table"] if n not in SUPERVISED),
                        key=_row_order)
        if active:
            lines.append("- active cells, val mIoU across the last fifth of their epochs "
                         f"(points; NOT flat beyond {FLAT_POINTS}): " + "; ".join(
                             f"{n} {_points(s['table'][n], 'last_fifth_rise')}"
                             + ("" if s["table"][n]["flat"] else " (NOT flat)") for n in active))
        for seed, sources in s["start_models"].items():
            for source, start in sources.items():
                lines.append(f"- seed {seed}'s ASFDA / ADA start models ({source}), val %: "
                             + _start_models(start))
        lines.append("- CPU models that ran each seed (runs; pairs and budget curves join "
                     "runs of one CPU only): " + "; ".join(
                         f"seed {seed}: " + ", ".join(f"{cpu} ({n})" for cpu, n in cpus.items())
                         for seed, cpus in s["cpus"].items()))
        reals = [(n, c["real_scan"]) for n, c in s["table"].items() if c.get("real_scan")]
        if reals:
            lines.append("- real SemanticKITTI scan mIoU %: " + "; ".join(
                f"{n} {fmt(r)}" for n, r in sorted(reals, key=lambda x: _row_order(x[0]))))
        if s["differences"]:
            lines += ["", "| paired difference (points) | " + " | ".join(SETTINGS) + " |",
                      "|---|---|---|---|"]
            for other in BASELINES:
                key = f"VCD - {other.capitalize()}"
                row = [s["differences"].get(st, {}).get(key) for st in SETTINGS]
                lines.append(f"| {key} | " + " | ".join(
                    "-" if d is None else f"{_interval(d)}{' *' if d['excludes_zero'] else ''}"
                    for d in row) + " |")
            lines.append("\n`*`: the 95% interval excludes 0.")
        for base, curve in s["budget_curves"].items():
            points = sorted(curve.items(), key=lambda x: int(x[0]))
            lines.append(f"- budget curve {base}, over the seeds that ran every budget so far "
                         f"(n={points[0][1]['n']}): " + ", ".join(
                             f"{b} voxel{'s' * (int(b) > 1)} {fmt(iv)}" for b, iv in points))
        for base, variants in s["ablations"].items():
            lines.append(f"- ablations of {base} (variant - official, points): " + ", ".join(
                f"{v} {_interval(d)}{' *' if d['excludes_zero'] else ''}"
                for v, d in variants.items()))
        for name in SUPERVISED:
            if name in s["table"]:
                lines += ["", *_runs_table(name, s["table"][name])]
    return "\n".join(lines) + "\n"


def _earlier_schedules(summary: dict, scale: Scale) -> str:
    """'TASK CELL seeds 0, 1 (150 epochs; the preset: 200)' for each cell with results of
    another length than the preset's, '; '-joined ('' where there are none)."""
    found = []
    for task, s in summary.items():
        for name, cell in sorted(s["table"].items(), key=lambda x: _row_order(x[0])):
            planned = planned_epochs(Cell(name), scale)
            other = defaultdict(list)
            for seed, epochs in cell["epochs"].items():
                if epochs is not None and epochs != planned:
                    other[epochs].append(seed)
            found += [f"{task} {name} seed{'s' * (len(seeds) > 1)} "
                      f"{', '.join(map(str, sorted(seeds)))} ({epochs} epochs; the preset: "
                      f"{planned})" for epochs, seeds in sorted(other.items())]
    return "; ".join(found)


def _runs_table(name: str, cell: dict) -> list[str]:
    """A supervised cell's runs as Markdown table lines, one row a seed, with the run of
    another schedule that a rerun replaced."""
    lines = [f"| {name} seed | epochs | val mIoU % | best (epoch) | last fifth (points) "
             "| last fifth, Theil-Sen | real scan % | minutes | threads | CPU "
             "| the run it replaced |",
             "|---" * 11 + "|"]
    rises = dict(zip(cell["run_seeds"], _rise_texts(cell)))
    reals = cell["real_scan_by_seed"]
    for seed, run in sorted(cell["runs"].items()):
        lines.append("| " + " | ".join([
            str(seed), str(cell["epochs"][seed]), _opt(cell["miou_by_seed"].get(seed)),
            f"{_opt(run['best'])} ({run['best_epoch']})", rises[seed],
            _opt(run["robust_rise"], "+.1f"),
            _opt(reals.get(seed)), _opt(run["minutes"], ".0f"),
            ", ".join(map(str, run["threads"] or [])) or "-", run["cpu"] or "not recorded",
            _replacement(cell, seed)]) + " |")
    return lines


def _replacement(cell: dict, seed: int) -> str:
    """'150 epochs: 55.3 (now +2.9), last fifth +1.8, real scan 18.4', or '-'."""
    old = cell["replaced"].get(seed)
    if old is None:
        return "-"
    now = cell["miou_by_seed"][seed]
    rise = old["last_fifth_rise"]
    return (f"{old['epochs']} epochs: {old['miou']:.1f} (now {now - old['miou']:+.1f})"
            + ("" if rise is None else f", last fifth {rise:+.1f}")
            + ("" if old["real_scan"] is None else f", real scan {old['real_scan']:.1f}"))


def _opt(value: float | None, spec: str = ".1f") -> str:
    """``value`` in the format ``spec``, or '-' where there is none."""
    return "-" if value is None else format(value, spec)


def _extra_seeds(preset: dict) -> str:
    seeds = preset.get("extra_seeds")
    if not seeds:
        return ""
    return f", its budget curve and ablations at seeds {', '.join(map(str, seeds))}"


def _wall_time(summary: dict) -> str:
    """The finished cells' count and training time, summed over tasks."""
    done = [t["wall"] for t in summary.values()]
    runs, hours = sum(d["runs"] for d in done), sum(d["seconds"] for d in done) / 3600
    return f"{runs} runs finished, {hours:.1f} h of training in all (one process each)."


def _minutes_table(summary: dict) -> list[str]:
    """Median wall minutes per run of each kind, per task, as Markdown lines."""
    tasks = list(summary)
    note = ("Wall minutes per run, median (runs): a run's own training over all its "
            "invocations, at the threads its result file names, alone or beside another "
            "invocation (a few results miss some of their invocations: benchmarks/README.md "
            "names them).")
    lines = [note, "",
             "| | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
    for kind in (*SUPERVISED, *SETTINGS):
        row = [summary[t]["minutes_per_run"].get(kind) for t in tasks]
        if any(row):
            lines.append(f"| {kind} | " + " | ".join(
                "-" if m is None else f"{m['median']:.0f} ({m['runs']})" for m in row) + " |")
    return lines


def _start_models(start: dict) -> str:
    """'recorded 25.5; the recorded model: A, B; not recorded: C; 25.1 (trained again): D'."""
    groups: dict = defaultdict(list)
    for name, value in start["cells"].items():
        if value is None:
            groups["not recorded"].append(name)
        elif value == start["recorded"]:  # the same model: the same figure, bit for bit
            groups["the recorded model"].append(name)
        else:
            groups[f"{value:.1f} (trained again)"].append(name)
    return f"recorded {_opt(start['recorded'])}; " + "; ".join(
        f"{k}: {', '.join(v)}" for k, v in groups.items())


def _per_seed(cell: dict, texts: list[str]) -> str:
    """'seed 0 A, seed 1 B': one text per run, named by its seed (the lists' order)."""
    return ", ".join(f"seed {seed} {text}" for seed, text in zip(cell["run_seeds"], texts))


def _rise_texts(cell: dict) -> list[str]:
    """'+1.2 ± 0.4' per run (the lists' order): the last fifth's rise and its error."""
    return ["-" if r is None else f"{r:+.1f}" + ("" if e is None else f" ± {e:.1f}")
            for r, e in zip(cell["last_fifth_rise"], cell["last_fifth_rise_error"])]


def _rises(cell: dict) -> str:
    return _per_seed(cell, _rise_texts(cell))


def _points(cell: dict, key: str) -> str:
    return _per_seed(cell, [_opt(c, "+.1f") for c in cell[key]])


def _interval(d: dict) -> str:
    if d["low"] is None:
        return f"{d['mean']:+.1f} (n=1)"
    return f"{d['mean']:+.1f} [{d['low']:+.1f}, {d['high']:+.1f}] (n={d['n']})"


def _row_order(name: str) -> tuple:
    kind = run_kind(name)
    if kind in SUPERVISED:  # before the active rows (Source-only) or after them
        return (0 if kind == "Source-only" else 9, name)
    strategy = name.partition("-")[2]
    order = ("random", "entropy", "margin", "vcd")
    return (1 + SETTINGS.index(kind), order.index(strategy) if strategy in order else 9)


def plot(summary: dict, path: Path) -> None:
    """Per task: the supervised val curves (top), the budget curve with intervals and the
    paired differences with intervals (bottom)."""
    from pcal.render.scans import quiet_pyvista

    pv = quiet_pyvista()
    tasks = list(summary)
    plotter = pv.Plotter(off_screen=True, window_size=[560 * len(tasks), 900],
                         shape=(2, len(tasks)))
    for i, task in enumerate(tasks):
        s = summary[task]
        plotter.subplot(0, i)
        chart = pv.Chart2D()
        for name, color in (("Source-only", "tab:blue"), ("Target-only", "black")):
            for curve in s["curves"].get(name, {}).values():
                y = [100 * (v or 0.0) for v in curve]
                chart.line(np.arange(1, len(y) + 1), y, color=color, width=1.5)
        chart.title = f"{task}: Source-only (blue), Target-only (black)"
        chart.x_axis.label, chart.y_axis.label = "epoch", "target val mIoU %"
        plotter.add_chart(chart)
        plotter.subplot(1, i)
        chart = pv.Chart2D()
        rows = [(f"{st} {k}", d) for st, ds in s["differences"].items() for k, d in ds.items()]
        ends = [0.0]  # the zero line stays inside the axis, as do the intervals' ends
        for y, (_label, d) in enumerate(rows):
            low, high = (d["low"], d["high"]) if d["low"] is not None else (d["mean"],) * 2
            ends += [low, high]
            chart.line([low, high], [y, y], color="tab:red" if d["excludes_zero"] else "gray",
                       width=3)
            chart.scatter([d["mean"]], [y], color="black", size=8)
        if rows:
            chart.line([0, 0], [-0.5, len(rows) - 0.5], color="black", width=1, style="--")
            chart.y_axis.tick_locations = list(range(len(rows)))
            chart.y_axis.tick_labels = [label for label, _ in rows]
            pad = 0.1 * (max(ends) - min(ends) or 1.0)
            chart.x_range = [min(ends) - pad, max(ends) + pad]
        chart.title = "paired differences, points (red: 95% interval excludes 0)"
        chart.y_axis.label = ""
        chart.x_axis.label = "VCD - other, val mIoU points"
        plotter.add_chart(chart)
    plotter.screenshot(str(path))
    plotter.close()


def plot_budget(curves: dict[str, dict], title: str, path: Path) -> None:
    """val mIoU % against voxels per scan, each budget a separate run: mean and 95% interval."""
    from pcal.render.scans import quiet_pyvista

    pv = quiet_pyvista()
    plotter = pv.Plotter(off_screen=True, window_size=[800, 560])
    chart = pv.Chart2D()
    for (base, curve), color in zip(curves.items(), ("tab:red", "gray")):
        budgets = sorted(curve, key=int)
        x = np.array([int(b) for b in budgets], dtype=float)
        y = [curve[b]["mean"] for b in budgets]
        chart.line(x, y, color=color, width=2.5, label=base)
        chart.scatter(x, y, color=color, size=9, style="o")
        for xb, b in zip(x, budgets):
            if curve[b]["low"] is not None:
                chart.line([xb, xb], [curve[b]["low"], curve[b]["high"]], color=color, width=1.5)
    chart.title = f"{title}: budget curve, separate runs (bars: 95% interval over seeds)"
    chart.x_axis.label, chart.y_axis.label = "voxels per scan", "target val mIoU %"
    ends = [v for c in curves.values() for iv in c.values()
            for v in (iv["mean"], iv["low"], iv["high"]) if v is not None]
    chart.x_range = [0.5, 5.5]  # room for the end points' bars
    chart.y_range = [max(0.0, min(ends) - 2), max(ends) + 4]  # and above them for the legend
    chart.x_axis.tick_locations = [1, 2, 3, 4, 5]
    chart.x_axis.tick_labels = ["1", "2", "3", "4", "5"]
    plotter.add_chart(chart)
    plotter.screenshot(str(path))
    plotter.close()


def write_report(results: Path, preset_name: str, preset: dict,
                 variants: tuple[str, ...] = ("eval-mode", "no-cap", "pcal-recipe")) -> dict:
    """Summarize the result files under ``results`` into ``results.json``, ``.md`` and
    ``.png`` beside them; returns the summary."""
    command = f"python -m benchmarks.label_efficiency --preset {preset_name}"  # the whole run
    rows = load(results)
    summary = summarize(rows, variants)
    stem = results.parent / results.name
    atomic_write_text(stem.with_suffix(".json"), json.dumps(
        {"preset": preset_name, "settings": preset, "command": command,
         "runs": len(rows), "tasks": summary}, indent=1, allow_nan=False))
    atomic_write_text(stem.with_suffix(".md"), markdown(summary, preset_name, preset, command))
    if summary:
        plot(summary, stem.with_suffix(".png"))
    for task, s in summary.items():
        if s["budget_curves"]:
            plot_budget(s["budget_curves"], task,
                        results.parent / f"{results.name}_budget_{task.replace('->', '-')}.png")
    print(f"{len(rows)} results -> {stem}.json, .md" + (", .png" if summary else ""))
    return summary
