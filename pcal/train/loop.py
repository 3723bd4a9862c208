"""Supervised training (Source-only / Target-only): one visible loop.

SGD (momentum 0.9, weight decay 1e-4), a learning rate from a pure schedule (one warm-up epoch,
then cosine), augmentation seeded per (seed, epoch, scan), per-epoch validation, ``last.pt`` and
``best.pt`` written atomically, and one JSON line of metrics per epoch in ``metrics.jsonl``.
"""

from __future__ import annotations

import json
import math
import random
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.fileio import atomic_write_text
from pcal.train.checkpoint import build_model, load_checkpoint, save_checkpoint
from pcal.train.config import TrainConfig
from pcal.train.data import ScanDataset, collate
from pcal.train.inference import evaluate_split, resolve_device
from pcal.train.losses import segmentation_loss

METRICS_NAME = "metrics.jsonl"


def learning_rate(step: int, steps_per_epoch: int, epochs: int, base_lr: float) -> float:
    """Linear warm-up over the first epoch, then cosine decay to 0 at the last step.

    Examples
    --------
    >>> [round(learning_rate(s, 2, 3, 0.01), 4) for s in range(6)]
    [0.005, 0.01, 0.01, 0.0085, 0.005, 0.0015]
    """
    warm = steps_per_epoch
    if step < warm:
        return base_lr * (step + 1) / warm
    total = max(1, steps_per_epoch * epochs - warm)
    return base_lr * 0.5 * (1 + math.cos(math.pi * (step - warm) / total))


def _task_of(dataset: UnifiedDataset) -> dict:
    m = dataset.manifest
    return {"task": m.task, "class_names": m.class_names,
            "colors": [c["color"] for c in m.classes], "source_format": m.source_format,
            "unified_to_raw": m.unified_to_raw}


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
            "python": random.getstate()}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _datasets(cfg: TrainConfig) -> tuple[UnifiedDataset, list[str], UnifiedDataset | None]:
    data = UnifiedDataset(cfg.data)
    train_ids = data.scan_ids("train") if "train" in data.splits else []
    if not train_ids:
        raise OptionError("--data", f"{cfg.data} has no scans in split 'train'")
    val = UnifiedDataset(cfg.val) if cfg.val else (data if "val" in data.splits else None)
    if val is not None and val.manifest.class_names != data.manifest.class_names:
        raise OptionError("--val", f"{cfg.val} has other classes than {cfg.data} (task "
                                   f"{val.manifest.task} vs {data.manifest.task})")
    if val is not None and not ("val" in val.splits and val.scan_ids("val")):
        raise OptionError("--val", f"{val.root} has no scans in split 'val'")
    return data, train_ids, val


def fit(cfg: TrainConfig, resume: bool = False,
        on_step: Callable[[dict], None] | None = None,
        on_epoch: Callable[[dict], None] | None = None) -> dict:
    """Train per ``cfg`` into ``cfg.out``; with ``resume``, continue from ``out/last.pt``.

    Returns the last epoch's metrics. ``on_step`` gets {epoch, step, loss, lr, total_steps}
    after each step, ``on_epoch`` the metrics of each finished epoch.
    """
    cfg.check()
    device = resolve_device(cfg.device)
    data, train_ids, val = _datasets(cfg)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    model = build_model(asdict(cfg), data.manifest.num_classes).to(device)
    optimizer = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=0.9, weight_decay=1e-4)
    scaler = torch.amp.GradScaler(device.type, enabled=cfg.amp and device.type == "cuda")
    state = {"epoch": 0, "step": 0, "best_score": -math.inf}
    if resume:
        state = _resume(out / "last.pt", cfg, model, optimizer, scaler, device)
    elif (out / "last.pt").exists():
        raise OptionError(out, "already holds a run (last.pt); pass --resume to continue it "
                               "or choose another --out")
    atomic_write_text(out / "config.json", json.dumps(asdict(cfg), indent=2))

    scans = ScanDataset(data, train_ids, cfg.voxel_size,
                        augment_seed=cfg.seed if cfg.augment else None)
    steps_per_epoch = math.ceil(len(scans) / cfg.batch_size)
    metrics = {}
    for epoch in range(state["epoch"], cfg.epochs):
        scans.epoch = epoch
        order = np.random.default_rng([cfg.seed, epoch]).permutation(len(scans)).tolist()
        loader = torch.utils.data.DataLoader(scans, batch_size=cfg.batch_size, sampler=order,
                                             collate_fn=collate, num_workers=cfg.workers)
        model.train()
        start, losses = time.perf_counter(), []
        for batch in loader:
            lr = learning_rate(state["step"], steps_per_epoch, cfg.epochs, cfg.lr)
            for group in optimizer.param_groups:
                group["lr"] = lr
            with torch.autocast(device.type, dtype=torch.bfloat16 if device.type == "cpu"
                                else torch.float16, enabled=cfg.amp):
                logits = model(batch.inputs.to(device))
            loss = segmentation_loss(logits, batch.labels.to(device), cfg.loss)
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
            state["step"] += 1
            losses.append(loss.item())
            if on_step is not None:
                on_step({"epoch": epoch, "step": state["step"], "loss": losses[-1], "lr": lr,
                         "total_steps": steps_per_epoch * cfg.epochs})
        seconds = time.perf_counter() - start
        metrics = {"epoch": epoch + 1, "step": state["step"], "loss": float(np.mean(losses)),
                   "lr": lr, "scans_per_s": len(scans) / seconds}
        if val is not None:
            metrics["val_miou"] = evaluate_split(model, val, "val", cfg.voxel_size, device).miou
        # best.pt: the best val mIoU (without val data: the lowest training loss)
        score = metrics.get("val_miou", -metrics["loss"])
        improved = score > state["best_score"]
        state["epoch"] = epoch + 1
        state["best_score"] = max(score, state["best_score"])
        checkpoint = {"config": asdict(cfg), "task": _task_of(data),
                      "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                      "scaler": scaler.state_dict(), "rng": _rng_state(), "metrics": metrics,
                      **state}
        with open(out / METRICS_NAME, "a") as f:  # before last.pt: see _truncate_metrics
            f.write(json.dumps(metrics) + "\n")
        if improved:
            save_checkpoint(out / "best.pt", checkpoint)
        save_checkpoint(out / "last.pt", checkpoint)
        if on_epoch is not None:
            on_epoch(metrics)
    return metrics


def _resume(path: Path, cfg: TrainConfig, model, optimizer, scaler, device) -> dict:
    checkpoint = load_checkpoint(path, device=str(device))
    if checkpoint["config"] != asdict(cfg):
        changed = sorted(k for k, v in asdict(cfg).items() if checkpoint["config"].get(k) != v)
        raise OptionError(path, f"was made with other options ({', '.join(changed)}); resume "
                                "with the same command")
    model.load_state_dict(checkpoint["model"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    scaler.load_state_dict(checkpoint["scaler"])
    _set_rng_state(checkpoint["rng"])
    _truncate_metrics(path.parent / METRICS_NAME, checkpoint["epoch"])
    return {k: checkpoint[k] for k in ("epoch", "step", "best_score")}


def _truncate_metrics(path: Path, epochs: int) -> None:
    """Keep the metrics of the epochs the checkpoint holds (an epoch's line is written before
    its checkpoint, so a killed run may have written one line more, never fewer)."""
    if path.is_file():
        lines = path.read_text().splitlines()[:epochs]
        atomic_write_text(path, "".join(line + "\n" for line in lines))

