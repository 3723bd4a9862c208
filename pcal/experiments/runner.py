"""Running an experiment: each run trained (or resumed) in its folder and written as a
:class:`~pcal.experiments.results.RunResult`; a run whose result file is there is skipped, a
killed run resumes from its checkpoint, and ``nproc`` runs go side by side (a cell after the
cell it starts from).
"""

from __future__ import annotations

import json
import multiprocessing
import shutil
import statistics
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path

from pcal import threads
from pcal.errors import OptionError
from pcal.experiments.experiment import Experiment, Run
from pcal.experiments.results import RunResult
from pcal.fileio import atomic_write_text
from pcal.nn import kernels
from pcal.train.checkpoint import LAST
from pcal.train.config import TrainConfig
from pcal.train.loop import CONFIG_NAME, METRICS_NAME, fit

#: Seconds a run spent in earlier invocations, kept in its folder until it finishes.
SECONDS_NAME = "seconds.txt"


class OutOfTimeError(Exception):
    """The invocation reached its deadline; the run in progress resumes next time."""


def metrics_of(out: Path) -> list[dict]:
    """The metrics lines (one per epoch) of the run in ``out`` (none where it has not run)."""
    path = out / METRICS_NAME
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines()]


#: Options a result may differ in from a rerun of its cell: where the data and runs are.
WHERE = ("out", "data", "val", "init", "source", "device", "workers")


def pending(experiment: Experiment) -> list[Run]:
    """The runs whose result file is not there yet, in order, and the start runs whose model
    one of them needs but whose folder is gone (results kept, runs not: a fresh clone), made
    again; raises :class:`OptionError` naming a result file that a run of other options made
    (the experiment's config changed since)."""
    todo = []
    for run in experiment.runs():
        path = experiment.result_path(run)
        if path.is_file():
            check_made_alike(path, experiment.train_config(run))
        else:
            todo.append(run)
    remade = {Run(run.seed, run.cell.start) for run in todo if run.cell.start is not None
              and not (experiment.run_folder(Run(run.seed, run.cell.start)) / LAST).is_file()}
    return [run for run in experiment.runs() if run in todo or run in remade]


def check_made_alike(path: Path, cfg: TrainConfig) -> None:
    """Raise :class:`OptionError` where the result in ``path`` was trained with other options
    than ``cfg`` (where the data and runs are aside)."""
    made = TrainConfig.from_dict(RunResult.read(path).config, path).options()
    wanted = cfg.options()
    changed = sorted(k for k in wanted if k not in WHERE and made[k] != wanted[k])
    if changed:
        raise OptionError(path, f"was made with other options ({', '.join(changed)}): give "
                                "another --out, or remove the results to run them again")


def start_over_if_resized(cfg: TrainConfig) -> None:
    """Remove a run folder made for a schedule of another length, so that the run trains
    from epoch 0 on its own schedule (resuming would go on from the old schedule's end)."""
    made = Path(cfg.out) / CONFIG_NAME
    if made.is_file() and json.loads(made.read_text())["schedule"]["epochs"] != cfg.num_epochs:
        shutil.rmtree(cfg.out)


def run_one(experiment: Experiment, run: Run, deadline: float | None = None,
            on_epoch: Callable[[dict], None] | None = None) -> RunResult:
    """Train (or finish) ``run`` and write its result file; raises :class:`OutOfTimeError`
    at the first epoch end past ``deadline`` (a ``time.time()``) before the last."""
    cfg = experiment.train_config(run)
    start_over_if_resized(cfg)
    out = Path(cfg.out)
    spent_file = out / SECONDS_NAME
    spent = float(spent_file.read_text()) if spent_file.is_file() else 0.0
    started = time.perf_counter()

    def epoch_done(metrics: dict) -> None:
        atomic_write_text(spent_file, str(spent + time.perf_counter() - started))
        if on_epoch is not None:
            on_epoch(metrics)
        if deadline is not None and time.time() > deadline and metrics["epoch"] < cfg.num_epochs:
            raise OutOfTimeError(run.title)

    fit(cfg, resume=True, on_epoch=epoch_done)
    result = result_of(run, cfg, metrics_of(out), spent + time.perf_counter() - started)
    path = experiment.result_path(run)
    path.parent.mkdir(parents=True, exist_ok=True)
    result.write(path)
    spent_file.unlink(missing_ok=True)
    return result


def result_of(run: Run, cfg: TrainConfig, lines: list[dict], seconds: float) -> RunResult:
    """The result of a finished run from its metrics lines."""
    last_round = next((line["round"] for line in reversed(lines) if "round" in line), {})
    start = metrics_of(Path(cfg.model.init).parent)[-1] if cfg.model.init else {}
    return RunResult(
        cell=run.cell.name, seed=run.seed, val_miou=lines[-1].get("val_miou"),
        class_iou=lines[-1].get("val_iou"),
        curve=[line.get("val_miou") for line in lines],
        loss_curve=[line.get("loss") for line in lines], epochs=len(lines),
        steps=lines[-1]["step"], seconds=round(seconds, 1),
        threads=sorted({line["threads"] for line in lines if "threads" in line}),
        config=cfg.to_dict(), labelled_voxels=last_round.get("annotated_voxels"),
        labelled_points=last_round.get("labelled_points"),
        labelled_share=last_round.get("labelled_share"), start_miou=start.get("val_miou"),
        machine={"cpu": threads.cpu_name(), "date": time.strftime("%Y-%m-%d"),
                 "sparse_conv": (kernels.status()[1] if cfg.device == "cpu"
                                 else f"pure torch ({cfg.device})")})


def run_experiment(experiment: Experiment, nproc: int = 1, deadline: float | None = None,
                   on_event: Callable[[str], None] = print) -> list[RunResult]:
    """Run every pending run of ``experiment`` (``nproc`` side by side, each on its share of
    this process's threads) and return every result there is; ``on_event`` hears of each
    start and end. Raises :class:`OutOfTimeError` where ``deadline`` stopped it."""
    experiment.check()
    todo = pending(experiment)
    if nproc <= 1:
        for run in todo:
            on_event(f"{run.title} ...")
            result = run_one(experiment, run, deadline)
            on_event(f"{run.title}: val mIoU {_percent(result.val_miou)}")
    elif todo:
        _run_side_by_side(experiment, todo, nproc, deadline, on_event)
    return load_results(experiment)


def _run_side_by_side(experiment: Experiment, todo: list[Run], nproc: int,
                      deadline: float | None, on_event: Callable[[str], None]) -> None:
    """:func:`run_one` of ``todo`` in ``nproc`` processes, a run once its start cell is done."""
    per_process = max(1, threads.current() // nproc)
    context = multiprocessing.get_context("spawn")
    running: dict[Future, Run] = {}
    with ProcessPoolExecutor(nproc, mp_context=context, initializer=threads.use,
                             initargs=(str(per_process),)) as pool:
        while todo or running:
            for run in [r for r in todo if _ready(experiment, r, [*todo, *running.values()])]:
                if len(running) >= nproc:
                    break
                todo.remove(run)
                on_event(f"{run.title} ...")
                running[pool.submit(run_one, experiment, run, deadline)] = run
            if not running:  # what is left waits on a run that failed
                raise RuntimeError(f"{todo[0].title}: its start model was not made")
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                run = running.pop(future)
                result = future.result()  # a failure (or OutOfTimeError) stops the rest
                on_event(f"{run.title}: val mIoU {_percent(result.val_miou)}")


def _ready(experiment: Experiment, run: Run, unfinished) -> bool:
    """Whether ``run``'s start cell (if any) has its result and is not among ``unfinished``
    (to run or running)."""
    start = run.cell.start
    if start is None:
        return True
    before = Run(run.seed, start)
    return before not in unfinished and experiment.result_path(before).is_file()


def load_results(experiment: Experiment) -> list[RunResult]:
    """The results of the experiment's runs that are there."""
    return [RunResult.read(path) for run in experiment.runs()
            if (path := experiment.result_path(run)).is_file()]


def estimate_seconds(experiment: Experiment, run: Run,
                     step_seconds: float | None = None) -> float | None:
    """The seconds ``run`` may take, less what its folder holds already: its steps x the
    median seconds per step of the experiment's finished runs (ADA counted twice: two
    forward passes a step), or else x ``step_seconds`` (a measured step, see
    :func:`time_a_step`); None where neither is known."""
    rate = seconds_per_step(load_results(experiment))
    rate = step_seconds if rate is None else rate
    if rate is None:
        return None
    cfg = experiment.train_config(run)
    done = metrics_of(Path(cfg.out))
    return (rate * planned_steps(experiment, run) * _forwards(run.cell.setting)
            * (1 - len(done) / cfg.num_epochs))


def seconds_per_step(results) -> float | None:
    """The median seconds per optimizer step of finished ``results`` (ADA's counted as two:
    two forward passes a step); None before any."""
    rates = [r.seconds / (r.steps * _forwards(r.config.get("setting", ""))) for r in results
             if r.steps]
    return statistics.median(rates) if rates else None


def time_a_step(cfg: TrainConfig, repeats: int = 2) -> float:
    """The median seconds of a training step (forward and backward) of ``cfg``'s network on
    its first train scan, times its scans per step: the cost of one optimizer step, without
    data loading or validation."""

    from pcal.datasets.unified import UnifiedDataset
    from pcal.train.checkpoint import build_model
    from pcal.train.data import ScanDataset, collate

    dataset = UnifiedDataset(cfg.data.root)
    batch = collate([ScanDataset(dataset, dataset.scan_ids("train")[:1], cfg.data.voxel_size)[0]])
    net = build_model(cfg, dataset.manifest.num_classes).train()
    times = []
    for _ in range(repeats + 1):  # the first warms up
        start = time.perf_counter()
        net(batch.inputs).square().mean().backward()
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:]) * cfg.scans_per_step


def planned_steps(experiment: Experiment, run: Run) -> int:
    """The optimizer steps of ``run``: epochs x steps per epoch (its train scans over the
    scans per step)."""
    from pcal.datasets.unified import UnifiedDataset

    cfg = experiment.train_config(run)
    scans = len(UnifiedDataset(cfg.data.root).scan_ids("train"))
    return cfg.num_epochs * -(-scans // cfg.scans_per_step)


def _forwards(setting: str) -> int:
    return 2 if setting == "ada" else 1


def _percent(miou: float | None) -> str:
    return "-" if miou is None else f"{100 * miou:.1f}%"
