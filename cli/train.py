"""Network commands: ``pcal train``, ``pcal evaluate``, ``pcal predict``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cli.common import console, counting_progress, listed, reports_errors
from pcal.nn import MODELS
from pcal.select.strategies import REDUCTIONS, STRATEGIES
from pcal.train.config import ACTIVE, DEVICES, LOSSES, SCHEDULES, SUPERVISED
from pcal.voxel import ROUNDINGS

app = typer.Typer()

_DEVICE = Annotated[str, typer.Option(help=f"{listed(DEVICES)}. E.g. --device cuda.")]


@app.command("train", epilog="Examples: pcal train --setting target-only --data kitti_u "
                            "--out runs/target --width 0.5 --epochs 20 --batch-size 2 | "
                            "pcal train --setting asfda --data kitti_u --init runs/src/best.pt "
                            "--strategy vcd --budget 5 --out runs/asfda")
@reports_errors
def train_cmd(
    setting: Annotated[str, typer.Option(help=f"{listed(SUPERVISED)} (supervised: every "
                                         f"label of --data), or {listed(ACTIVE)} (active: "
                                         "--data's train split is the pool to label). E.g. "
                                         "--setting asfda.")],
    data: Annotated[Path, typer.Option(help="Converted dataset to train on (its train split; "
                                       "in the active settings, the target). E.g. --data "
                                       "kitti_u.")],
    out: Annotated[Path, typer.Option(help="Run folder: config, checkpoints last.pt / best.pt, "
                                      "metrics.jsonl, and the label store labels/. E.g. "
                                      "--out runs/src.")],
    strategy: Annotated[str, typer.Option(help=f"Active: {listed(STRATEGIES)}. E.g. "
                                          "--strategy vcd.")] = "vcd",
    budget: Annotated[int, typer.Option(help="Active: voxels labelled per scan in all. E.g. "
                                        "--budget 5.")] = 5,
    per_round: Annotated[int, typer.Option(help="Active: voxels per scan per round. E.g. "
                                           "--per-round 1.")] = 1,
    rounds_every: Annotated[int, typer.Option(help="Active: a selection round before epoch 0 "
                                              "and every F epochs. E.g. --rounds-every 3.")
                            ] = 3,
    select_voxel_size: Annotated[float, typer.Option(help="Active: selection voxel size in "
                                                     "metres. E.g. --select-voxel-size 0.25.")
                                 ] = 0.25,
    select_rounding: Annotated[str, typer.Option(help=f"Active: {listed(ROUNDINGS)} of the "
                                                 "selection grid (trunc: the official code). "
                                                 "E.g. --select-rounding trunc.")] = "floor",
    reduce: Annotated[str, typer.Option(help="Active: reduction of point scores per voxel, "
                                        f"{listed(REDUCTIONS)}. E.g. --reduce max.")] = "max",
    init: Annotated[Path | None, typer.Option(help="asfda / ada: the source-pretrained "
                                              "checkpoint. E.g. --init runs/src/best.pt.")
                    ] = None,
    source: Annotated[Path | None, typer.Option(help="ada: the labelled source dataset. E.g. "
                                                "--source syn_u.")] = None,
    source_batch_size: Annotated[int | None, typer.Option(help="ada: source scans per step "
                                                          "(default: --batch-size). E.g. "
                                                          "--source-batch-size 2.")] = None,
    source_epochs: Annotated[int, typer.Option(help="ada: stop the source term after this "
                                               "many epochs (the official 30). E.g. "
                                               "--source-epochs 10.")] = 30,
    pause_for_annotation: Annotated[bool, typer.Option(
        "--pause-for-annotation/--oracle",
        help="Active: stop after exporting each round's queries for a person (then pcal "
             "annotate --import, then --resume), or label them from the ground truth "
             "(--oracle, the default).")] = False,
    val: Annotated[Path | None, typer.Option(help="Dataset whose val split is evaluated each "
                                             "epoch (default: --data's own val split). E.g. "
                                             "--val kitti_u.")] = None,
    model: Annotated[str, typer.Option(help=f"{listed(MODELS)}. E.g. --model spvcnn.")
                     ] = "minkunet",
    width: Annotated[float, typer.Option(help="Channel width multiplier; 0.5 or 0.25 for CPU. "
                                         "E.g. --width 0.5.")] = 1.0,
    epochs: Annotated[int | None, typer.Option(help="Epochs (default: the official 10 for "
                                               "source-only / target-only, 50 for the active "
                                               "settings). E.g. --epochs 20.")] = None,
    batch_size: Annotated[int | None, typer.Option(help="Scans per step (default: 16; ada 8, "
                                                   "plus 8 source scans). E.g. --batch-size "
                                                   "4.")] = None,
    lr: Annotated[float | None, typer.Option(help="Peak learning rate (SGD); default: "
                                             "--lr-per-sample x scans per step x processes. "
                                             "E.g. --lr 0.05.")] = None,
    lr_per_sample: Annotated[float, typer.Option(help="The official rule's learning rate per "
                                                 "scan of a step (0.16 at batch 16). E.g. "
                                                 "--lr-per-sample 0.01.")] = 0.01,
    schedule: Annotated[str, typer.Option(help=f"{listed(SCHEDULES)}: one warm-up epoch, then "
                                          "cosine (official: from and down to 0.001 x lr). "
                                          "E.g. --schedule official.")] = "official",
    loss: Annotated[str, typer.Option(help=f"{listed(LOSSES)}. E.g. --loss ce.")
                    ] = "ce+lovasz",
    label_smoothing: Annotated[float, typer.Option(help="Label smoothing of the "
                                                   "cross-entropy. E.g. --label-smoothing "
                                                   "0.1.")] = 0.1,
    clip_grad_norm: Annotated[float, typer.Option(help="Clip the gradients' norm to this (0: "
                                                  "no clipping). E.g. --clip-grad-norm 10.")
                              ] = 10.0,
    voxel_size: Annotated[float, typer.Option(help="Training grid in metres (the selection "
                                              "grid is --select-voxel-size). E.g. "
                                              "--voxel-size 0.05.")] = 0.05,
    device: _DEVICE = "cpu",
    amp: Annotated[bool, typer.Option(help="Mixed precision (float16 on CUDA, bfloat16 on "
                                      "CPU).")] = False,
    seed: Annotated[int, typer.Option(help="Seed of weights, order and augmentation. E.g. "
                                      "--seed 0.")] = 0,
    workers: Annotated[int, typer.Option(min=0, help="Data-loader processes. E.g. "
                                         "--workers 2.")] = 0,
    augment: Annotated[bool, typer.Option(help="Random rotation, scaling, flips and "
                                          "translation of training scans.")] = True,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out from last.pt.")
                      ] = False,
    nproc: Annotated[int, typer.Option(min=1, help="Processes (DistributedDataParallel: gloo "
                                       "on CPU, nccl on CUDA); launches torchrun. E.g. "
                                       "--nproc 2.")] = 1,
) -> None:
    """Train a MinkUNet / SPVCNN: fully supervised (Source-only, Target-only) or actively (AL, ASFDA, ADA: rounds of voxel selection and labelling between epochs)."""  # noqa: E501
    from pcal.train.config import TrainConfig
    from pcal.train.loop import fit

    if nproc > 1 and "WORLD_SIZE" not in os.environ:
        raise typer.Exit(_launch_torchrun(nproc))
    optional = {"val": val, "init": init, "source": source}
    cfg = TrainConfig(setting=setting, data=str(data), out=str(out),
                      model=model, width=width, epochs=epochs, batch_size=batch_size, lr=lr,
                      lr_per_sample=lr_per_sample, schedule=schedule, loss=loss,
                      label_smoothing=label_smoothing, clip_grad_norm=clip_grad_norm or None,
                      voxel_size=voxel_size,
                      device=device, amp=amp, seed=seed, workers=workers, augment=augment,
                      strategy=strategy, budget=budget, per_round=per_round,
                      rounds_every=rounds_every, select_voxel_size=select_voxel_size,
                      select_rounding=select_rounding,
                      reduce=reduce, source_batch_size=source_batch_size,
                      source_epochs=source_epochs, pause_for_annotation=pause_for_annotation,
                      **{k: str(v) if v is not None else None for k, v in optional.items()})
    if os.environ.get("RANK", "0") != "0":  # another process of a torchrun: rank 0 reports
        fit(cfg, resume=resume)
        return
    progress = Progress(TextColumn("epoch {task.fields[epoch]}"), BarColumn(),
                        MofNCompleteColumn(),
                        TextColumn("loss {task.fields[loss]:.3f} lr {task.fields[lr]:.4f}"),
                        TimeElapsedColumn(), console=console)
    bar = progress.add_task("train", total=None, epoch=0, loss=0.0, lr=0.0)

    def on_step(s: dict) -> None:  # the run has started: show the bar
        progress.start()
        progress.update(bar, completed=s["step"], total=s["total_steps"], epoch=s["epoch"] + 1,
                        loss=s["loss"], lr=s["lr"])

    def on_epoch(m: dict) -> None:
        val_text = f", val mIoU {100 * m['val_miou']:.1f}" if "val_miou" in m else ""
        if "round" in m:
            r = m["round"]
            progress.console.print(f"round {r['round']} ({r['strategy']}): "
                                   f"{r['annotated_voxels']:,} voxels labelled in all, "
                                   f"{100 * r['labelled_share']:.3f}% of points")
        progress.console.print(f"epoch {m['epoch']}: loss {m['loss']:.4f}, "
                               f"{m['scans_per_s']:.2f} scans/s{val_text}")

    try:
        metrics = fit(cfg, resume=resume, on_step=on_step, on_epoch=on_epoch)
    finally:
        if progress.live.is_started:
            progress.stop()
    if "paused" in metrics:
        store = out / "labels"
        console.print(f"Paused for round {metrics['paused']}: its queries are in "
                      f"{metrics['queries']}. Label them, run pcal annotate --data {cfg.data} "
                      f"--store {store} --import DIR, then the same pcal train command with "
                      "--resume.")
        return
    console.print(f"Run in {out}: last.pt, best.pt, metrics.jsonl ({json.dumps(metrics)})")


def _launch_torchrun(nproc: int) -> int:
    """Run this same command under torchrun with ``nproc`` processes; returns its exit code."""
    args, skip = [], False
    for arg in sys.argv[1:]:
        if skip or arg.startswith("--nproc="):
            skip = False
            continue
        if arg == "--nproc":
            skip = True
            continue
        args.append(arg)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc_per_node={nproc}", "-m", "cli.main", *args]
    return subprocess.run(command).returncode


def iou_table(evaluation, title: str) -> Table:
    """Per-class IoU (n/a where a class is in neither truth nor prediction) and mIoU."""
    table = Table("class", "IoU %", title=title)
    for name, iou in zip(evaluation.class_names, evaluation.ious):
        table.add_row(name, "n/a" if iou != iou else f"{100 * iou:.1f}")
    table.add_row("[bold]mIoU[/]", f"[bold]{100 * evaluation.miou:.1f}[/]")
    return table


@app.command("evaluate", epilog="Example: pcal evaluate --checkpoint runs/src/best.pt "
                               "--data kitti_u --split val --out preds --json eval.json")
@reports_errors
def evaluate_cmd(
    checkpoint: Annotated[Path, typer.Option(help="A checkpoint of pcal train. E.g. "
                                             "--checkpoint runs/src/best.pt.")],
    data: Annotated[Path, typer.Option(help="Converted dataset with ground truth. E.g. "
                                       "--data kitti_u.")],
    split: Annotated[str, typer.Option(help="Split to evaluate. E.g. --split val.")] = "val",
    out: Annotated[Path | None, typer.Option(help="Also write native predictions (raw ids) "
                                             "as OUT/sequences/SS/predictions/NNNNNN.label. "
                                             "E.g. --out preds.")] = None,
    device: _DEVICE = "cpu",
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the result as "
                                                  "JSON here. E.g. --json eval.json.")] = None,
) -> None:
    """Evaluate a checkpoint on a split: confusion matrix, per-class IoU and mIoU over all points."""  # noqa: E501
    from pcal.datasets.unified import UnifiedDataset
    from pcal.fileio import atomic_write_text
    from pcal.train.evaluation import evaluate_checkpoint

    progress, advance = counting_progress("evaluating", len(UnifiedDataset(data).scan_ids(split)))
    with progress:
        result = evaluate_checkpoint(checkpoint, data, split, device, out, on_scan=advance)
    if json_out is not None:  # first: a closed pipe on stdout must not lose it
        atomic_write_text(json_out, json.dumps(result.to_dict(), indent=2))
    console.print(iou_table(result, f"{data} {split} ({result.scans} scans)"))
    missing = [n for n, v in zip(result.class_names, result.ious) if v != v]
    if missing:
        console.print(f"n/a (in neither ground truth nor predictions, left out of the mean): "
                      f"{', '.join(missing)}; with them as 0, as the official code counts, "
                      f"mIoU is {100 * result.miou_absent_as_zero:.1f}")


@app.command("predict", epilog="Example: pcal predict --checkpoint runs/src/best.pt "
                              "scans/*.bin --out preds --native --save-probs")
@reports_errors
def predict_cmd(
    inputs: Annotated[list[Path], typer.Argument(help="Unlabelled scans: .bin (x4 or x5), "
                                                 ".ply, .pcd, .npy. E.g. scans/*.pcd.")],
    checkpoint: Annotated[Path, typer.Option(help="A checkpoint of pcal train. E.g. "
                                             "--checkpoint runs/src/best.pt.")],
    out: Annotated[Path, typer.Option(help="Output folder for NAME.label files. E.g. "
                                      "--out preds.")],
    native: Annotated[bool, typer.Option(help="Write the training dataset's raw ids instead "
                                         "of unified train ids.")] = False,
    save_probs: Annotated[bool, typer.Option(help="Also write NAME.probs.npy, (N, C) "
                                             "float32 class probabilities.")] = False,
    device: _DEVICE = "cpu",
) -> None:
    """Predict per-point classes of unlabelled scans (no labels needed)."""
    from pcal.train.predict import predict_files

    progress, advance = counting_progress("predicting", len(inputs))
    with progress:
        written = predict_files(checkpoint, inputs, out, native=native, save_probs=save_probs,
                                device=device, on_file=lambda _: advance())
    console.print(f"Wrote {len(written)} files to {out}")
