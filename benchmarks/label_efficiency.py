"""Label efficiency on pcal's simulator: the paper's Table 1 with paired seeds, a budget curve
from separate runs and the recipe's ablations, one result file per finished cell.

Four tasks (synthetic -> kitti64 and -> poss40, kitti64 <-> nuscenes32). Every run follows the
official recipe (``configs/minkunet/TASK/SETTING.yaml``: learning rate per sample x scans per
step, cross-entropy + Lovasz with label smoothing, clipping, the official schedule, K + 1
outputs, the loss on voxels, online selection, the point cap) with the preset's scale on top.
A seed fixes the simulated data, the Source-only model and the order, so cells of one seed
are compared pairwise. Each finished (task, cell, seed) is written to
``results/label_efficiency_PRESET/TASK/CELL/seedN.json`` and skipped by a rerun; a run that
reaches ``--minutes`` stops after its current epoch and the next invocation resumes it from
its checkpoint in ``--work``. ``--report`` only rebuilds the tables and plots
(``benchmarks/label_report.py``) from the result files; ``--pending`` lists the runs still to
do, with the epochs the work folder holds of each and the median wall minutes of the finished
runs of its kind on its task.

    python -m benchmarks.label_efficiency --preset cpu              # this 2-core machine
    python -m benchmarks.label_efficiency --preset cpu --tasks synthetic-kitti64 --cells Target-only
    python -m benchmarks.label_efficiency --preset full --device cuda   # the paper's scale
    python -m benchmarks.label_efficiency --preset tiny             # minutes: does it all run
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import shutil
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TypeVar

import yaml

from benchmarks.common import REAL_DATA, cpu_name
from pcal import threads
from pcal.experiments import (
    BUDGET,
    SIMULATED_TASKS,
    Scale,
    TaskData,
    cell_config,
    convert_real_target,
    final_miou,
    get_task,
    make_task_data,
    metrics_of,
    run_cell,
)
from pcal.fileio import atomic_write_text
from pcal.signals import on_sigterm
from pcal.train.checkpoint import LAST
from pcal.train.config import TrainConfig
from pcal.train.loop import CONFIG_NAME, METRICS_NAME

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
CONFIGS = ROOT / "configs" / "minkunet"
T = TypeVar("T")
#: What a result keeps of the one it replaces (a run of the cell on a schedule of another
#: length, before the preset changed).
REPLACED_KEYS = ("epochs", "val_miou", "real_scan_miou", "curve", "seconds", "threads", "cpu",
                 "date")


@dataclass(frozen=True)
class Preset:
    """A scale and how many seeds: ``seeds`` for every cell, ``paired_seeds`` for the
    Random / Entropy / Margin / VCD cells of synthetic -> kitti64, and ``extra_seeds`` (the
    first ``seeds`` where None) for its budget curve and ablations."""

    scale: Scale
    seeds: int = 3
    paired_seeds: int = 5
    extra_seeds: tuple[int, ...] | None = None

    @property
    def extras_at(self) -> tuple[int, ...]:
        return self.extra_seeds or tuple(range(self.seeds))


def _scaled(epochs: int) -> dict:
    """The official active schedule (50 epochs, rounds at 0, 3, 6, 9, 12, the source term
    for 30) in units of ``epochs`` / 50."""
    return dict(active_epochs=epochs, rounds_every=max(1, round(3 * epochs / 50)),
                ada_source_epochs=round(30 * epochs / 50))


PRESETS = {
    # 48 train + 16 val target scans (4 sequences of 16), out to 15 m: a 0.1 m grid keeps
    # the 0.25 m selection voxel 2.5 training voxels wide at about 24k voxels a scan.
    # Source-only 60 epochs: at 40 it still rose 1.1 points over its last fifth, at 60 it is
    # flat. Target-only 200: at 60 and at 90 it still rose over its last fifth
    # (synthetic->kitti64, seed 0: 36.2% and 43.0%, +2.9 points across the last fifth at 90);
    # at 150, 4 of its 14 runs still rose more than a point (+1.3 to +1.8 ± 0.3 to 0.7); two
    # of those trained 200 epochs as pilots gained 2.9 and 0.3 points (results/
    # label_efficiency_cpu_pilot). The 150-epoch results stay until their 200-epoch reruns
    # replace them (each new result keeps the old figures under "replaces").
    # The budget curve and ablations pair with a seed's official cells, so they run where
    # those did, on one CPU model: seed 0's official cells ran on a CPU gone by the time its
    # extras could run (another CPU's rounding moved its AL-VCD by 7.9 points), seed 4's on the
    # CPU that runs the extras.
    "cpu": Preset(Scale(64, 64, 0.25, 0.1, source_epochs=60, target_epochs=200, batch_size=2,
                        lr=None, finetune_lr=None, sequences=4, range_max=15.0,
                        **_scaled(17)), extra_seeds=(1, 2, 4)),
    "tiny": Preset(Scale(4, 6, 0.25, 0.3, source_epochs=2, target_epochs=3, batch_size=1,
                         lr=None, finetune_lr=None, sequences=2, range_max=15.0,
                         **_scaled(5)), seeds=2, paired_seeds=2),
    "full": Preset(Scale(200, 200, 1.0, 0.05, source_epochs=50, target_epochs=50,
                         batch_size=16, lr=None, finetune_lr=None, sequences=2,
                         **_scaled(50))),
}
STRATEGIES_OF = {"synthetic->kitti64": ("random", "entropy", "margin", "vcd"),
                 "kitti64->nuscenes32": ("random", "entropy", "margin", "vcd"),
                 "synthetic->poss40": ("random", "vcd"),
                 "nuscenes32->kitti64": ("random", "vcd")}
PAIRED_TASK = "synthetic->kitti64"
#: Ablations: name -> the options they change over the official recipe (``pcal-recipe``
#: changes the recipe itself: :func:`pcal_recipe`).
VARIANTS = {"eval-mode": {"select_mode": "eval"}, "no-cap": {"point_cap": "all"},
            "pcal-recipe": {}}
CURVE_BUDGETS = (1, 2, 3)
CURVE_CELLS = ("ASFDA-vcd", "ASFDA-random")
ABLATION_CELLS = ("AL-vcd", "ASFDA-vcd")
#: Options a scale sets (the rest of a config file is the recipe).
SCALE_OPTIONS = {"setting", "out", "data", "val", "init", "source", "device", "seed", "width",
                 "voxel_size", "epochs", "batch_size", "lr", "strategy", "budget", "per_round",
                 "rounds_every", "source_batch_size", "source_epochs", "workers"}


@dataclass(frozen=True)
class Cell:
    """One cell: ``base`` (``Target-only``, ``ASFDA-vcd``, ...), at ``budget`` voxels per scan,
    with an ablation ``variant`` (a key of :data:`VARIANTS`) or none."""

    base: str
    budget: int = BUDGET
    variant: str | None = None

    @property
    def name(self) -> str:
        return " ".join([self.base, *([f"b{self.budget}"] if self.budget != BUDGET else []),
                         *([self.variant] if self.variant else [])])

    @property
    def slug(self) -> str:
        return self.name.lower().replace(" ", "_")


def task_slug(task: str) -> str:
    return task.replace("->", "-")


def main_cells(task: str) -> list[Cell]:
    """Source-only, Target-only and each setting x strategy of ``task``."""
    return [Cell("Source-only"), Cell("Target-only"),
            *(Cell(f"{setting}-{strategy}") for setting in ("AL", "ASFDA", "ADA")
              for strategy in STRATEGIES_OF[task])]


def plan(preset: Preset, tasks: list[str]) -> list[tuple[str, Cell, int]]:
    """Every (task, cell, seed) in the order run: the main cells of every task for the first
    ``seeds`` seeds, then synthetic -> kitti64's further paired seeds, its budget curve and its
    ablations (at the preset's ``extras_at`` seeds)."""
    runs = [(task, cell, seed) for task in tasks for seed in range(preset.seeds)
            for cell in main_cells(task)]
    if PAIRED_TASK in tasks:
        runs += [(PAIRED_TASK, cell, seed) for seed in range(preset.seeds, preset.paired_seeds)
                 for cell in main_cells(PAIRED_TASK)]
        runs += [(PAIRED_TASK, Cell(base, budget=b), seed) for seed in preset.extras_at
                 for b in CURVE_BUDGETS for base in CURVE_CELLS]
        runs += [(PAIRED_TASK, cell, seed) for seed in preset.extras_at for v in VARIANTS
                 for cell in ablation_cells(v)]
    return runs


def ablation_cells(variant: str) -> list[Cell]:
    """The cells of one ablation: AL-vcd and ASFDA-vcd, after the Source-only model they start
    from where the variant changes the network's outputs (pcal's recipe)."""
    cells = [Cell(base, variant=variant) for base in ABLATION_CELLS]
    return [source_cell(cells[-1]), *cells] if source_cell(cells[-1]).variant else cells


def source_cell(cell: Cell) -> Cell:
    """The Source-only cell whose model ``cell`` starts from (ASFDA, ADA)."""
    return Cell("Source-only", variant=cell.variant if cell.variant == "pcal-recipe" else None)


@functools.cache
def official_recipe(task: str, setting: str) -> dict:
    """The options of ``configs/minkunet/TASK/SETTING.yaml`` that a scale does not set."""
    path = CONFIGS / get_task(task).class_map / f"{setting}.yaml"
    data = yaml.safe_load(path.read_text())
    cfg = TrainConfig.from_dict({**data, "out": "-"}, path)
    return {k: v for k, v in cfg.options().items() if k not in SCALE_OPTIONS}


def pcal_recipe(task: str, setting: str) -> dict:
    """pcal's own defaults for the switches where they differ from the official code, the
    official values for the rest (learning-rate rule, loss, schedule)."""
    defaults = TrainConfig(setting, "-").options()
    switches = ("outputs", "loss_on", "select_mode", "point_cap", "select_rounding")
    return {**official_recipe(task, setting), **{k: defaults[k] for k in switches}}


def cell_run(cell: Cell, task: str, data: TaskData, runs: Path, scale: Scale, seed: int,
             device: str) -> TrainConfig:
    """The training run of ``cell``: the official recipe (or pcal's) under the scale."""
    recipe = pcal_recipe if cell.variant == "pcal-recipe" else official_recipe
    cfg = cell_config(cell.base, data, runs, scale, seed, device,
                      recipe=functools.partial(recipe, task))
    change = dict(VARIANTS.get(cell.variant, {}))
    if cfg.active:
        change = {**change, "budget": cell.budget}
    if cfg.model.init:
        change["init"] = str(runs / source_cell(cell).slug / LAST)
    return cfg.with_options(out=str(runs / cell.slug), **change)


#: The real scan converted for a task's target once per invocation (not once per cell).
_real_target = functools.cache(convert_real_target)


class OutOfTimeError(Exception):
    """The invocation reached its time limit; the run in progress resumes next time."""


def seed_folder(work: Path, task: str, seed: int) -> Path:
    """Where ``work`` keeps one seed of a task: its data, runs, and time files."""
    return work / task_slug(task) / f"seed{seed}"


def result_path(results: Path, task: str, cell: Cell, seed: int) -> Path:
    return results / task_slug(task) / cell.slug / f"seed{seed}.json"


def planned_epochs(cell: Cell, scale: Scale) -> int:
    """The epochs a run of ``cell`` trains under ``scale``."""
    supervised = {"Source-only": scale.source_epochs, "Target-only": scale.target_epochs}
    return supervised.get(cell.base, scale.active_epochs)


def superseded(path: Path, cell: Cell, scale: Scale) -> dict | None:
    """The result file at ``path`` where a schedule of another length made it (the preset's
    epochs changed since: the cell is to run again), else None."""
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    return None if result["epochs"] == planned_epochs(cell, scale) else result


def start_over_if_resized(cfg: TrainConfig) -> None:
    """Remove a run folder made for a schedule of another length, so that the run trains from
    epoch 0 on its own schedule (resuming would go on from the old schedule's end)."""
    made = Path(cfg.out) / CONFIG_NAME
    if made.is_file() and json.loads(made.read_text())["schedule"]["epochs"] != cfg.num_epochs:
        shutil.rmtree(cfg.out)


def run_one(task: str, cell: Cell, seed: int, preset: Preset, work: Path, results: Path,
            device: str, real_data: Path | None, deadline: float) -> dict:
    """Train (or finish) one cell of one seed, evaluate it, write its result file (keeping
    the figures of the result it replaces, where the preset's epochs changed)."""
    start = time.perf_counter()
    scale = preset.scale
    path = result_path(results, task, cell, seed)
    replaced = superseded(path, cell, scale)
    seed_work = seed_folder(work, task, seed)
    data = make_task_data(seed_work / "data", task, scale, seed)
    runs = seed_work / "runs"
    cfg = cell_run(cell, task, data, runs, scale, seed, device)
    start_over_if_resized(cfg)
    spent = seed_work / "seconds"  # earlier invocations' time on a run they did not finish
    source_seconds = 0.0
    if cfg.model.init:
        # the Source-only model of this seed, finished (or trained again) where its run
        # stopped or its checkpoint is missing: its result file may be another
        # machine's, whose CPU rounds differently (the result records what it started from)
        source_cfg = cell_run(source_cell(cell), task, data, runs, scale, seed, device)
        start_over_if_resized(source_cfg)
        _, source_seconds = timed(spent / f"{cell.slug}-start-model.txt",
                                  lambda: train(source_cfg, deadline))
    lines, seconds = timed(spent / f"{cell.slug}.txt", lambda: train(cfg, deadline))
    real = _real_target(real_data, task, seed_work / "real_u")
    real_miou = None if real is None else final_miou(cfg, real, "train")
    result = {
        "task": task, "cell": cell.name, "base": cell.base, "budget": cell.budget,
        "variant": cell.variant, "seed": seed, "val_miou": lines[-1]["val_miou"],
        "curve": [line.get("val_miou") for line in lines],
        "loss_curve": [line.get("loss") for line in lines],
        "real_scan_miou": real_miou,
        "labelled": next((line["round"] for line in reversed(lines) if "round" in line), None),
        "epochs": len(lines), "threads": sorted({line.get("threads") for line in lines} - {None}),
        "seconds": seconds, "seconds_this_invocation": time.perf_counter() - start,
        "start_model": start_model(cfg, source_seconds), "scans": scan_counts(data),
        "config": cfg.to_dict(), "machine": platform.machine(), "cpu": cpu_name(),
        "date": time.strftime("%Y-%m-%d"),
        **({"replaces": {k: replaced.get(k) for k in REPLACED_KEYS}} if replaced else {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(result, indent=1))
    return result


def timed(spent: Path, work: Callable[[], T]) -> tuple[T, float]:
    """``work()`` and the seconds it took, counting the earlier invocations that stopped in it
    (out of time, interrupted, killed or failed: kept in ``spent`` until it finishes)."""
    earlier = float(spent.read_text()) if spent.is_file() else 0.0
    start = time.perf_counter()
    try:
        value = work()
    except BaseException:  # the run resumes from its checkpoint next time
        spent.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(spent, str(earlier + time.perf_counter() - start))
        raise
    spent.unlink(missing_ok=True)
    return value, earlier + time.perf_counter() - start


def train(cfg: TrainConfig, deadline: float) -> list[dict]:
    """Run (or resume) ``cfg``; raise :class:`OutOfTimeError` at the first epoch end past
    ``deadline`` (a ``time.perf_counter()`` value) before the last."""
    def check(metrics: dict) -> None:
        if time.perf_counter() > deadline and metrics["epoch"] < cfg.num_epochs:
            raise OutOfTimeError(cfg.out)

    return run_cell(cfg, Path(cfg.out).name, on_epoch=check)


def start_model(cfg: TrainConfig, seconds: float) -> dict | None:
    """What an ASFDA / ADA cell started from: its Source-only run's epochs and last val mIoU
    (a Source-only trained again on another CPU is a slightly different model; the report
    checks it against the recorded one), and the ``seconds`` this cell spent training it
    (0 where it was there already)."""
    if not cfg.model.init:
        return None
    lines = metrics_of(Path(cfg.model.init).parent)
    return {"val_miou": lines[-1]["val_miou"], "epochs": len(lines), "seconds": seconds}


def scan_counts(data: TaskData) -> dict:
    from pcal.datasets.unified import UnifiedDataset

    source, target = UnifiedDataset(data.source), UnifiedDataset(data.target)
    return {"source_train": len(source.scan_ids("train")),
            "target_train": len(target.scan_ids("train")),
            "target_val": len(target.scan_ids("val"))}


def pending(runs: list[tuple[str, Cell, int]], results: Path,
            scale: Scale) -> Iterator[tuple[str, Cell, int]]:
    """The runs whose result file is not there yet, or is superseded (:func:`superseded`)."""
    return ((t, c, s) for t, c, s in runs if not (path := result_path(results, t, c, s)).is_file()
            or superseded(path, c, scale))


def epochs_started(work: Path, task: str, cell: Cell, seed: int) -> int:
    """The epochs of a run that ``work`` holds (0 where it has not started there)."""
    run = seed_folder(work, task, seed) / "runs" / cell.slug
    return len(metrics_of(run)) if (run / METRICS_NAME).is_file() else 0


def partners(task: str, cell: Cell) -> list[Cell]:
    """The cells whose run of a seed the report pairs a run of ``cell`` with: a variant's
    official cell, a budget run's other budgets, a strategy's other strategies in its setting
    (none for Source-only and Target-only)."""
    if cell.base in ("Source-only", "Target-only"):
        return []
    if cell.variant:
        return [Cell(cell.base)]
    if cell.budget != BUDGET:
        return [Cell(cell.base, budget=b) for b in (*CURVE_BUDGETS, BUDGET) if b != cell.budget]
    setting, _, strategy = cell.base.partition("-")
    return [Cell(f"{setting}-{other}") for other in STRATEGIES_OF[task] if other != strategy]


def other_cpus(cells: dict[str, dict[int, dict]], task: str, cell: Cell, seed: int,
               here: str) -> list[str]:
    """The CPU models of the finished runs that a run of ``cell`` at ``seed`` would pair with,
    where none of them ran on ``here`` (the report pairs runs of one CPU model only)."""
    cpus = {row.get("cpu") or "not recorded" for p in partners(task, cell)
            if (row := cells.get(p.name, {}).get(seed))}
    return [] if here in cpus else sorted(cpus)


def print_pending(runs: list[tuple[str, Cell, int]], results: Path, work: Path,
                  scale: Scale) -> None:
    """List the runs still to do, in the order an invocation runs them, each with the wall
    minutes to expect (:func:`expected_minutes`), the epochs the work folder holds, and where
    the runs it would pair with ran on another CPU model than this one."""
    from benchmarks.label_report import by_cell, load, run_minutes

    todo = list(pending(runs, results, scale))
    rows, here = load(results), cpu_name()
    todo_keys = {(t, c.name, s) for t, c, s in todo}

    def key(row: dict) -> tuple[str, str, int]:
        return row["task"], row["cell"], row["seed"]

    # a run to do that has a result has one of another length (:func:`superseded`)
    stale = {key(r): r for r in rows if key(r) in todo_keys}
    current = by_cell([r for r in rows if key(r) not in stale])
    finished = by_cell(rows)
    medians = {task: run_minutes(cells) for task, cells in current.items()}
    expected = [expected_minutes(medians.get(t, {}), c, stale.get((t, c.name, s)), scale)
                for t, c, s in todo]
    known = [m for m, _ in filter(None, expected) if m is not None]
    print(f"{len(todo)} of {len(runs)} runs to do"
          + (f"; {len(known)} of them about {sum(known) / 60:.1f} h of wall time, by the "
             "finished runs" if known else ""))
    for (task, cell, seed), guess in zip(todo, expected):
        started = epochs_started(work, task, cell, seed)
        elsewhere = other_cpus(finished.get(task, {}), task, cell, seed, here)
        notes = [*([guess[1]] if guess else []),
                 *([f"{started} epochs in the work folder"] if started else []),
                 *([f"the runs it pairs with ran on {', '.join(elsewhere)}, not this CPU"]
                   if elsewhere else [])]
        print(f"  {task} {cell.name} seed {seed}" + (f" ({'; '.join(notes)})" if notes else ""))


def expected_minutes(medians: dict[str, dict], cell: Cell, old: dict | None,
                     scale: Scale) -> tuple[float | None, str] | None:
    """The wall minutes a run may take (None where unknown) and a note on them: the median
    finished run of its kind on its task on the schedule planned now (``medians``, as
    :func:`~benchmarks.label_report.run_minutes` gives them); else, for a run that replaces
    a result of another length (``old``), that run's time scaled by the epochs; None where
    nothing tells."""
    from benchmarks.label_report import run_kind

    median = medians.get(run_kind(cell.name), {}).get("median")
    by_kind = None if median is None else f"runs of its kind: about {median:.0f} min"
    if old is None:
        return None if median is None else (median, by_kind)
    epochs = planned_epochs(cell, scale)
    note = f"replaces its {old['epochs']}-epoch result, {epochs} now"
    if median is not None:
        return median, f"{note}; {by_kind}"
    if not old.get("seconds"):
        return None, note
    before = old["seconds"] / 60
    minutes = before * epochs / old["epochs"]
    return minutes, f"{note}: about {minutes:.0f} min, its {before:.0f} scaled"


def refuse_unplanned(parser: argparse.ArgumentParser, option: str, given: list | None,
                     planned: set) -> None:
    """Exit 2 naming what ``option`` gave that the chosen tasks' plan lacks."""
    if missing := [v for v in given or [] if v not in planned]:
        parser.error(f"{option}: the chosen tasks plan no {', '.join(map(repr, missing))} "
                     f"(they plan: {', '.join(map(str, sorted(planned)))})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    parser.add_argument("--tasks", nargs="+", choices=[task_slug(t) for t in SIMULATED_TASKS],
                        help="default: all four")
    parser.add_argument("--cells", nargs="+", help="cell names to run (e.g. Target-only "
                        "'ASFDA-vcd b1' 'AL-vcd eval-mode'), in the plan's order whatever "
                        "the order given (--pending shows it); default: all")
    parser.add_argument("--seeds", type=int, nargs="+", help="default: the preset's")
    parser.add_argument("--minutes", type=float, default=150.0,
                        help="stop after the epoch that passes this much time")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", default="auto")
    parser.add_argument("--work", type=Path, help="runs and checkpoints (default: "
                        "results/tmp/PRESET)")
    parser.add_argument("--real-data", type=Path, default=REAL_DATA)
    parser.add_argument("--results", type=Path, help="the result files (default: "
                        "results/label_efficiency_PRESET)")
    parser.add_argument("--report", action="store_true", help="only rebuild the report")
    parser.add_argument("--pending", action="store_true",
                        help="only list the runs still to do (and how long runs of each "
                        "kind took)")
    args = parser.parse_args()
    from benchmarks.label_report import write_report

    preset = PRESETS[args.preset]
    results = args.results or RESULTS / f"label_efficiency_{args.preset}"
    chosen = [(t, c, s) for t, c, s in plan(preset, SIMULATED_TASKS)
              if args.tasks is None or task_slug(t) in args.tasks]
    refuse_unplanned(parser, "--cells", args.cells, {c.name for _, c, _ in chosen})
    refuse_unplanned(parser, "--seeds", args.seeds, {s for _, _, s in chosen})
    runs = [(t, c, s) for t, c, s in chosen
            if (args.cells is None or c.name in args.cells)
            and (args.seeds is None or s in args.seeds)]
    if not runs:  # each cell and each seed given is planned, but not one cell at one seed
        at = sorted({s for _, c, s in chosen if c.name in args.cells})
        parser.error(f"--seeds: the chosen tasks plan the cells given at seeds "
                     f"{', '.join(map(str, at))} only")
    work = args.work or RESULTS / "tmp" / args.preset
    if args.report:
        write_report(results, args.preset, asdict(preset))
        return
    if args.pending:
        try:
            print_pending(runs, results, work, preset.scale)
            sys.stdout.flush()
        except BrokenPipeError:  # the reader stopped early (``--pending | head``)
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return
    todo = list(pending(runs, results, preset.scale))
    print(f"{len(runs)} runs planned, {len(runs) - len(todo)} done, threads "
          f"{threads.use(args.threads)}", flush=True)
    deadline = time.perf_counter() + 60 * args.minutes
    with on_sigterm(signal.default_int_handler):  # a kill unwinds as Ctrl-C does
        for task, cell, seed in todo:
            print(f"{task} {cell.name} seed {seed} ...", flush=True)
            try:
                r = run_one(task, cell, seed, preset, work, results, args.device,
                            args.real_data, deadline)
            except OutOfTimeError as stop:
                print(f"out of time ({args.minutes:.0f} min) in {stop}: run again to resume")
                break
            except KeyboardInterrupt:
                print(f"stopped in {task} {cell.name} seed {seed}: run again to resume")
                raise SystemExit(130) from None
            print(f"  val mIoU {100 * r['val_miou']:.1f}% "
                  f"({r['seconds_this_invocation']:.0f} s)", flush=True)
            write_report(results, args.preset, asdict(preset))


if __name__ == "__main__":
    main()
