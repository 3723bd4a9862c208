"""Training in every setting: one visible loop.

Source-only / Target-only train on all labels; AL, ASFDA and ADA run a selection round
(:func:`pcal.train.active.selection_step`) before epoch 0 and every F epochs and train on the
labelled target points; ADA adds a labelled source batch to every step. SGD (momentum 0.9,
weight decay 1e-4), a learning rate from a pure schedule (one warm-up epoch, then cosine),
augmentation seeded per (seed, epoch, scan), per-epoch validation, ``last.pt`` and ``best.pt``
written atomically, and one JSON line of metrics per epoch in ``metrics.jsonl``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pcal.datasets.unified import UnifiedDataset
from pcal.errors import BadFileError, OptionError, first_line
from pcal.fileio import atomic_write_text, exclusive, read_text
from pcal.select.store import LabelStore
from pcal.train.active import (
    OnlineRound,
    SelectionStep,
    check_run_store,
    label_store,
    selection_step,
)
from pcal.train.checkpoint import (
    BEST,
    LAST,
    Task,
    build_model,
    check_progress,
    load_checkpoint,
    load_weights,
    numpy_state,
    python_state,
    rng_state_data,
    save_checkpoint,
)
from pcal.train.config import TrainConfig
from pcal.train.data import Batch, ScanDataset, collate
from pcal.train.distributed import ALONE, Ranks, start, stop
from pcal.train.evaluation import evaluate_split
from pcal.train.losses import segmentation_loss
from pcal.train.predictor import Predictor, device_name, resolve_device

METRICS_NAME = "metrics.jsonl"
CONFIG_NAME = "config.json"


def learning_rate(step: int, steps_per_epoch: int, epochs: int, base_lr: float,
                  schedule: str = "official") -> float:
    """The learning rate of ``step`` (0, 1, ...): a linear warm-up over the first epoch, then
    cosine decay.

    ``official`` (the official code's ``linear_warmup_with_cosdecay``, floor m = 0.001): the
    warm-up rises from m x lr, and the decay is (1 - m) x cos-half of (step - warm-up) / all
    steps, plus m. ``cosine-to-zero`` (pcal's earlier one): the warm-up rises from lr / steps
    and the cosine reaches 0 at the last step.

    Examples
    --------
    >>> [round(learning_rate(s, 2, 3, 0.01), 4) for s in range(6)]
    [0.0, 0.005, 0.01, 0.0093, 0.0075, 0.005]
    >>> [round(learning_rate(s, 2, 3, 0.01, "cosine-to-zero"), 4) for s in range(6)]
    [0.005, 0.01, 0.01, 0.0085, 0.005, 0.0015]
    """
    warm = steps_per_epoch
    if schedule == "official":
        floor = 0.001
        if step < warm:
            return base_lr * ((1 - floor) * step / warm + floor)
        ratio = (step - warm) / (steps_per_epoch * epochs)
        return base_lr * ((1 - floor) * 0.5 * (1 + math.cos(math.pi * ratio)) + floor)
    if step < warm:
        return base_lr * (step + 1) / warm
    total = max(1, steps_per_epoch * epochs - warm)
    return base_lr * 0.5 * (1 + math.cos(math.pi * (step - warm) / total))


@dataclass
class RunProgress:
    """Where a run stands: epochs and optimizer steps done, the score of its ``best.pt``,
    and (active runs) the round-0 model's val mIoU; a checkpoint holds it."""

    epoch: int = 0
    step: int = 0
    best_score: float = -math.inf
    initial_val_miou: float | None = None

    def to_checkpoint(self) -> dict:
        """The checkpoint's keys of the progress (``initial_val_miou`` where there is one)."""
        data = dataclasses.asdict(self)
        if self.initial_val_miou is None:
            del data["initial_val_miou"]
        return data


def _rng_state() -> dict:
    return rng_state_data(torch.get_rng_state(), np.random.get_state(), random.getstate())


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(numpy_state(state["numpy"]))
    random.setstate(python_state(state["python"]))


def _datasets(cfg: TrainConfig) -> tuple[UnifiedDataset, list[str], UnifiedDataset | None]:
    data = UnifiedDataset(cfg.data.root)
    train_ids = data.scan_ids("train") if "train" in data.splits else []
    if not train_ids:
        raise OptionError("--data", f"{cfg.data.root} has no scans in split 'train'")
    val_root = cfg.data.val
    val = UnifiedDataset(val_root) if val_root else (data if "val" in data.splits else None)
    if val is not None and val.manifest.class_names != data.manifest.class_names:
        raise OptionError("--val", f"{val_root} has other classes than {cfg.data.root} (task "
                                   f"{val.manifest.task} vs {data.manifest.task})")
    if val is not None and not ("val" in val.splits and val.scan_ids("val")):
        raise OptionError("--val", f"{val.root} has no scans in split 'val'")
    return data, train_ids, val


def _source_scans(cfg: TrainConfig, data: UnifiedDataset) -> ScanDataset | None:
    """ADA's labelled source scans (None in the other settings)."""
    if cfg.setting != "ada":
        return None
    source = UnifiedDataset(cfg.ada.source)
    if source.manifest.class_names != data.manifest.class_names:
        raise OptionError("--source", f"{cfg.ada.source} has other classes than "
                                      f"{cfg.data.root}")
    ids = source.scan_ids("train") if "train" in source.splits else []
    if not ids:
        raise OptionError("--source", f"{cfg.ada.source} has no scans in split 'train'")
    return ScanDataset(source, ids, cfg.data.voxel_size,
                       cfg.seed + 1 if cfg.data.augment else None,
                       voxel_features=cfg.data.voxel_features)


def _order(cfg: TrainConfig, epoch: int, count: int, salt: int = 0) -> list[int]:
    """The seeded order of ``count`` scans in ``epoch``."""
    return np.random.default_rng([cfg.seed, epoch, salt]).permutation(count).tolist()


def _batches(scans: ScanDataset, cfg: TrainConfig, epoch: int, batch_size: int, salt: int = 0,
             ranks: Ranks = ALONE):
    """A loader over this rank's share of ``scans``, in the seeded order of ``epoch`` (padded so
    that every rank takes the same number of steps)."""
    scans.epoch = epoch
    order = _order(cfg, epoch, len(scans), salt)
    order += order[:(-len(order)) % ranks.world]
    return torch.utils.data.DataLoader(scans, batch_size=batch_size,
                                       sampler=ranks.shard(order), collate_fn=collate,
                                       num_workers=cfg.data.workers)


def _first_visits(scans: ScanDataset, cfg: TrainConfig, epoch: int, ranks: Ranks) -> set[str]:
    """The scans this rank visits first in ``epoch`` (the padding repeats some on others)."""
    order = _order(cfg, epoch, len(scans))
    return {scans.scan_ids[i] for i in ranks.shard(order)}


def _cycle(scans: ScanDataset, cfg: TrainConfig, epoch: int, ranks: Ranks):
    """Source batches without end: each pass over the source in a new seeded order."""
    for k in itertools.count():
        yield from _batches(scans, cfg, epoch, cfg.ada.batch_size or cfg.scans_per_step, 1 + k,
                            ranks)


def _network(cfg: TrainConfig, data: UnifiedDataset, device: torch.device) -> torch.nn.Module:
    """The network, seeded; for ASFDA / ADA with the source-pretrained weights of ``init``."""
    torch.manual_seed(cfg.seed)
    net = build_model(cfg, data.manifest.num_classes).to(device)
    if cfg.model.init is not None:
        init = load_checkpoint(cfg.model.init, device=str(device))
        Task(**init["task"]).check_same_classes(cfg.model.init, data.manifest.class_names)
        load_weights(net, init, cfg.model.init)
    return net


def fit(cfg: TrainConfig, resume: bool = False,
        on_step: Callable[[dict], None] | None = None,
        on_epoch: Callable[[dict], None] | None = None) -> dict:
    """Train per ``cfg`` into ``cfg.out``; with ``resume``, continue from ``out/last.pt``.

    Under torchrun, each process trains on its share of every epoch (DistributedDataParallel)
    and of every selection round; rank 0 validates and writes. Returns the last epoch's metrics
    (with ``paused`` and ``queries`` where the run stopped for annotation). ``on_step`` gets
    {epoch, step, loss, lr, total_steps} after each step, ``on_epoch`` the metrics of each
    finished epoch (rank 0 only).
    """
    cfg.check()
    ranks, process_device = start(device_name(cfg.device))
    store = label_store(cfg) if cfg.active else None
    try:  # one run per folder; an active run holds its store throughout (no select beside it)
        with (exclusive(cfg.out) if ranks.main else contextlib.nullcontext(),
              store.locked() if store is not None and ranks.main else contextlib.nullcontext()):
            return _fit(cfg, resume, ranks, resolve_device(process_device),
                        on_step if ranks.main else None, on_epoch if ranks.main else None,
                        store)
    finally:
        stop(ranks)


def _fit(cfg: TrainConfig, resume: bool, ranks: Ranks, device: torch.device,
         on_step, on_epoch, store: LabelStore | None) -> dict:
    data, train_ids, val = _datasets(cfg)
    if store is not None:
        check_run_store(cfg, data, store)
    source_scans = _source_scans(cfg, data)
    out = Path(cfg.out)
    net = _network(cfg, data, device)  # an unusable --init is refused before OUT is made
    out.mkdir(parents=True, exist_ok=True)
    model = torch.nn.parallel.DistributedDataParallel(net) if ranks.world > 1 else net
    peak_lr = cfg.peak_lr(ranks.world)  # the official rule counts every process's scans
    optimizer = torch.optim.SGD(net.parameters(), lr=peak_lr, momentum=0.9, weight_decay=1e-4)
    scaler = torch.amp.GradScaler(device.type, enabled=cfg.amp and device.type == "cuda")
    run = _start(out, cfg, resume, net, optimizer, scaler, device, ranks)
    scans = ScanDataset(data, train_ids, cfg.data.voxel_size,
                        augment_seed=cfg.seed if cfg.data.augment else None, label_store=store,
                        voxel_features=cfg.data.voxel_features)
    ranks.barrier()
    if ranks.main:  # once every input is known good
        atomic_write_text(out / CONFIG_NAME, json.dumps(cfg.to_dict(), indent=2))
    predictor = Predictor(net, Task.of(data.manifest), cfg.data.voxel_size, device,
                          cfg.data.voxel_features)
    steps_per_epoch = math.ceil(math.ceil(len(scans) / ranks.world) / cfg.scans_per_step)
    if (ranks.main and cfg.active and val is not None and run.epoch == 0
            and run.initial_val_miou is None):
        run.initial_val_miou = evaluate_split(predictor, val, "val").miou  # round 0
    metrics: dict = {}
    for epoch in range(run.epoch, cfg.num_epochs):
        step = (selection_step(cfg, epoch, predictor, data, store, ranks)
                if store is not None else SelectionStep())  # between epochs
        if step.paused is not None:
            if ranks.main:
                save_checkpoint(out / LAST, _checkpoint(cfg, predictor, optimizer, scaler, {},
                                                        run, store))
            ranks.barrier()
            return {**metrics, "paused": step.paused.round, "queries": str(step.paused.queries)}
        online = step.online
        if online is not None:
            online.owned = _first_visits(scans, cfg, epoch, ranks)
        start_time = time.perf_counter()
        loss, lr = _train_epoch(cfg, epoch, model, optimizer, scaler, scans, source_scans,
                                run, steps_per_epoch, ranks, device, on_step, online)
        round_stats = online.commit() if online is not None else step.stats
        metrics = {"epoch": epoch + 1, "step": run.step, "loss": loss, "lr": lr,
                   "scans_per_s": len(scans) / (time.perf_counter() - start_time),
                   "threads": torch.get_num_threads()}
        if round_stats is not None:
            metrics["round"] = round_stats
        if ranks.main:
            _end_epoch(cfg, val, predictor, optimizer, scaler, metrics, run, store)
        run.epoch = epoch + 1
        ranks.barrier()
        if on_epoch is not None:
            on_epoch(metrics)
    return metrics


def _train_epoch(cfg, epoch, model, optimizer, scaler, scans, source_scans, run: RunProgress,
                 steps_per_epoch: int, ranks: Ranks, device, on_step,
                 online: OnlineRound | None = None) -> tuple[float, float]:
    """One epoch of steps (selecting ``online``'s round in them); returns the mean loss over
    every process's steps and the last lr."""
    peak_lr = cfg.peak_lr(ranks.world)
    source_loss = cfg.ada.epochs is None or epoch < cfg.ada.epochs
    source_batches = (_cycle(source_scans, cfg, epoch, ranks) if source_scans is not None and
                      (source_loss or cfg.ada.keep_source_forward) else None)
    model.train()
    losses, lr = [], peak_lr
    for batch in _batches(scans, cfg, epoch, cfg.scans_per_step, ranks=ranks):
        lr = learning_rate(run.step, steps_per_epoch, cfg.num_epochs, peak_lr,
                           cfg.schedule.name)
        for group in optimizer.param_groups:
            group["lr"] = lr
        with torch.autocast(device.type, dtype=torch.bfloat16 if device.type == "cpu"
                            else torch.float16, enabled=cfg.amp):
            logits = model(batch.inputs.to(device))
            source_logits = None
            if source_batches is not None:  # ADA: source loss + target loss
                source = next(source_batches)
                with contextlib.nullcontext() if source_loss else torch.no_grad():
                    source_logits = model(source.inputs.to(device))  # (its statistics only)
                source_logits = source_logits if source_loss else None
        if online is not None:
            online.select(batch, logits.detach())
        loss = _loss(cfg, logits, batch, device)
        if source_logits is not None:
            loss = loss + _loss(cfg, source_logits, source, device)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        if cfg.loss.clip_grad_norm:
            scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.loss.clip_grad_norm)
        scaler.step(optimizer)
        scaler.update()
        run.step += 1
        losses.append(loss.item())
        if on_step is not None:
            on_step({"epoch": epoch, "step": run.step, "loss": losses[-1], "lr": lr,
                     "total_steps": steps_per_epoch * cfg.num_epochs})
    total, count = ranks.total([float(np.sum(losses)), float(len(losses))])
    return total / max(count, 1), lr


def _loss(cfg: TrainConfig, logits: torch.Tensor, batch: Batch, device) -> torch.Tensor:
    """The batch's loss on its points, or on its training voxels (their first points)."""
    labels = batch.labels.to(device)
    if cfg.loss.over == "voxels":
        representatives = batch.representatives.to(device)
        logits, labels = logits[representatives], labels[representatives]
    return segmentation_loss(logits, labels, cfg.loss.name, cfg.loss.label_smoothing,
                             class_zero=cfg.model.outputs == "k+1")


def _end_epoch(cfg, val, predictor: Predictor, optimizer, scaler, metrics: dict,
               run: RunProgress, store: LabelStore | None) -> None:
    """Rank 0's end of an epoch: validation, the metrics line, best.pt and last.pt."""
    if run.initial_val_miou is not None:
        metrics["initial_val_miou"] = run.initial_val_miou
    if val is not None:
        evaluation = evaluate_split(predictor, val, "val")
        miou = evaluation.miou
        metrics["val_miou"] = miou if math.isfinite(miou) else None  # None: no labelled point
        metrics["val_iou"] = dict(zip(evaluation.class_names, evaluation.ious.tolist()))
    # best.pt: the best val mIoU where it is defined, else the lowest training loss
    metrics["best_by"] = "val_miou" if metrics.get("val_miou") is not None else "loss"
    score = metrics["val_miou"] if metrics["best_by"] == "val_miou" else -metrics["loss"]
    improved = not (Path(cfg.out) / BEST).exists() or score > run.best_score
    if improved:
        run.best_score = score
    checkpoint = _checkpoint(cfg, predictor, optimizer, scaler, metrics,
                             dataclasses.replace(run, epoch=metrics["epoch"]), store)
    with open(Path(cfg.out) / METRICS_NAME, "a") as f:  # before last.pt: see _truncate_metrics
        f.write(json.dumps(_strict_json(metrics), allow_nan=False) + "\n")
    if improved:
        save_checkpoint(Path(cfg.out) / BEST, checkpoint)
    save_checkpoint(Path(cfg.out) / LAST, checkpoint)


def _checkpoint(cfg, predictor: Predictor, optimizer, scaler, metrics: dict,
                run: RunProgress, store: LabelStore | None) -> dict:
    rounds = len(store.rounds) if store is not None and store.exists() else 0
    return {"config": cfg.to_dict(), "task": predictor.task.to_dict(),
            "model": predictor.model.state_dict(),
            "optimizer": optimizer.state_dict(), "scaler": scaler.state_dict(),
            "rng": _rng_state(), "metrics": metrics, "label_rounds": rounds,
            **run.to_checkpoint()}


def _strict_json(value):
    """``value`` with every non-finite float as None (a metrics line is strict JSON)."""
    if isinstance(value, dict):
        return {k: _strict_json(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _start(out: Path, cfg: TrainConfig, resume: bool, model, optimizer, scaler, device,
           ranks: Ranks) -> RunProgress:
    """Where the run starts: from ``last.pt`` (``resume``), else from epoch 0, in a new folder
    or, with ``resume``, in one whose run stopped before its first checkpoint."""
    if resume and (out / LAST).exists():
        return _resume(out / LAST, cfg, model, optimizer, scaler, device, ranks)
    if (out / CONFIG_NAME).exists() or (out / LAST).exists():
        if not resume:
            raise OptionError(out, "already holds a run; pass --resume to continue it or "
                                   "choose another --out")
        _check_config(out / CONFIG_NAME, _read_config(out / CONFIG_NAME), cfg)
    if ranks.main:
        _truncate_metrics(out / METRICS_NAME, 0)
    return RunProgress()


def _read_config(path: Path) -> dict:
    """A run folder's ``config.json`` (empty where the run was killed before writing it)."""
    if not path.is_file():
        return {}
    try:
        return json.loads(read_text(path))
    except json.JSONDecodeError as e:
        raise BadFileError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None


def _check_config(path: Path, made_with: dict, cfg: TrainConfig, done: int = 0) -> None:
    """Refuse to resume a run made with other options; more epochs are allowed (the run goes
    on with the schedule of the new total), fewer than the ``done`` ones are not."""
    changed = [k for k in _differences(made_with, cfg.to_dict())
               if k not in ("schedule.epochs", "out")]  # a moved folder resumes where it is
    if changed:
        raise OptionError(path, f"was made with other options ({', '.join(changed)}); resume "
                                "with the same command (only --epochs may grow)")
    if cfg.num_epochs < done:
        raise OptionError("--epochs", f"{path.parent} has done {done} epochs already; give at "
                                      f"least {done} to resume it")


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """The keys (``section.field``) whose values differ between two nested configs."""
    keys = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            keys += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            keys.append(prefix + key)
    return keys


def _resume(path: Path, cfg: TrainConfig, model, optimizer, scaler, device,
            ranks: Ranks = ALONE) -> RunProgress:
    """Load ``last.pt`` into the run (every part checked before anything changes)."""
    checkpoint = load_checkpoint(path, device=str(device))
    check_progress(checkpoint, path)
    _check_config(path, checkpoint["config"], cfg, checkpoint["epoch"])
    load_weights(model, checkpoint, path)
    try:
        optimizer.load_state_dict(checkpoint["optimizer"])
        scaler.load_state_dict(checkpoint["scaler"])
        if any(p.shape != s["momentum_buffer"].shape for p, s in optimizer.state.items()
               if isinstance(s.get("momentum_buffer"), torch.Tensor)):
            raise ValueError("a momentum buffer's shape is not its weight's")
        _set_rng_state(checkpoint["rng"])
    except (ValueError, TypeError, KeyError, RuntimeError, AttributeError, IndexError) as e:
        raise BadFileError(path, f"invalid checkpoint: its optimizer, scaler or RNG state "
                                 f"cannot be restored ({first_line(e)[:120]})") from None
    if ranks.main:
        _truncate_metrics(path.parent / METRICS_NAME, checkpoint["epoch"])
    return RunProgress(checkpoint["epoch"], checkpoint["step"], checkpoint["best_score"],
                       checkpoint.get("initial_val_miou"))


def _truncate_metrics(path: Path, epochs: int) -> None:
    """Keep the metrics of the epochs the checkpoint holds (an epoch's line is written before
    its checkpoint, so a killed run may have written one line more, never fewer)."""
    if path.is_file():
        lines = path.read_text().splitlines()[:epochs]
        atomic_write_text(path, "".join(line + "\n" for line in lines))

