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

from cli.common import console, counted, counting_progress, listed, reports_errors
from pcal.errors import OptionError
from pcal.nn import MODELS
from pcal.select.options import SELECT_MODES
from pcal.select.strategies import REDUCTIONS, STRATEGIES, strategy_label
from pcal.train.config import (
    ACTIVE,
    DEVICES,
    LOSS_ON,
    LOSSES,
    OPTIONS,
    OUTPUTS,
    SCHEDULES,
    SUPERVISED,
    VOXEL_FEATURES,
)
from pcal.voxel import ROUNDINGS, check_point_cap

app = typer.Typer()

_DEVICE = Annotated[str, typer.Option(help=f"{listed(DEVICES)}. E.g. --device cuda.")]


def _opt(help_text: str, *names: str):
    return typer.Option(*names, help=help_text, show_default=False)


@app.command("train", epilog="Examples: pcal train --setting target-only --data kitti_u "
                            "--out runs/target --width 0.5 --epochs 20 --batch-size 2 | "
                            "pcal train --setting asfda --data kitti_u --init runs/src/best.pt "
                            "--strategy vcd --budget 5 --out runs/asfda | pcal train --config "
                            "configs/minkunet/syn2kitti/ada.yaml --source syn_u --target "
                            "kitti_u --init runs/src/best.pt --out runs/ada")
@reports_errors
def train_cmd(
    config: Annotated[Path | None, _opt("A run config: a YAML file (configs/ holds the "
                                        "official recipes) or a run's config.json; the "
                                        "options given here override it. E.g. --config "
                                        "configs/minkunet/syn2kitti/al.yaml.")] = None,
    setting: Annotated[str | None, _opt(f"{listed(SUPERVISED)} (supervised: every label of "
                                        f"--data), or {listed(ACTIVE)} (active: --data's train "
                                        "split is the pool to label). E.g. --setting asfda.")
                       ] = None,
    data: Annotated[Path | None, _opt("Converted dataset to train on (its train split; in "
                                      "the active settings, the target). E.g. --data kitti_u.",
                                      "--data", "--target")] = None,
    out: Annotated[Path | None, _opt("Run folder: config.json, checkpoints last.pt / best.pt, "
                                     "metrics.jsonl, and the label store labels/. E.g. --out "
                                     "runs/src.")] = None,
    strategy: Annotated[str | None, _opt(f"Active: {listed(STRATEGIES)} (default vcd). E.g. "
                                         "--strategy random.")] = None,
    budget: Annotated[int | None, _opt("Active: voxels labelled per scan in all (default 5). "
                                       "E.g. --budget 3.")] = None,
    per_round: Annotated[int | None, _opt("Active: voxels per scan per round (default 1). "
                                          "E.g. --per-round 1.")] = None,
    rounds_every: Annotated[int | None, _opt("Active: a selection round before epoch 0 and "
                                             "every F epochs (default 3). E.g. --rounds-every "
                                             "2.")] = None,
    select_voxel_size: Annotated[float | None, _opt("Active: selection voxel size in metres "
                                                    "(default 0.25). E.g. --select-voxel-size "
                                                    "0.5.")] = None,
    select_rounding: Annotated[str | None, _opt(f"Active: {listed(ROUNDINGS)} of the selection "
                                                "grid (default floor; trunc: the official "
                                                "code). E.g. --select-rounding trunc.")] = None,
    select_mode: Annotated[str | None, _opt(f"Active: {listed(SELECT_MODES)}: score with an "
                                            "eval-mode pass between epochs (default), or with "
                                            "each scan's own training forward of the "
                                            "selection epoch (the official code). E.g. "
                                            "--select-mode online.")] = None,
    point_cap: Annotated[str | None, _opt("Active: points of a voxel scored and labelled: all "
                                          "(default), auto (the official code: the "
                                          "99th-percentile voxel's count, at most 100) or a "
                                          "number. E.g. --point-cap auto.")] = None,
    reduce: Annotated[str | None, _opt("Active: reduction of point scores per voxel, "
                                       f"{listed(REDUCTIONS)} (default max). E.g. --reduce "
                                       "mean.")] = None,
    init: Annotated[Path | None, _opt("asfda / ada: the source-pretrained checkpoint. E.g. "
                                      "--init runs/src/best.pt.")] = None,
    source: Annotated[Path | None, _opt("ada: the labelled source dataset. E.g. --source "
                                        "syn_u.")] = None,
    source_batch_size: Annotated[int | None, _opt("ada: source scans per step (default: "
                                                  "--batch-size). E.g. --source-batch-size "
                                                  "2.")] = None,
    source_epochs: Annotated[int | None, _opt("ada: stop the source term after this many "
                                              "epochs (default: the official 30). E.g. "
                                              "--source-epochs 10.")] = None,
    keep_source_forward: Annotated[bool | None, _opt(
        "ADA: after --source-epochs, still pass a source batch through the network each step "
        "(no loss; its batch-norm statistics), as the official code (default: stop).",
        "--keep-source-forward/--stop-source-forward")] = None,
    pause_for_annotation: Annotated[bool | None, _opt(
        "Active: stop after exporting each round's queries for a person (then pcal annotate "
        "--import, then --resume), or label them from the ground truth (--oracle, the "
        "default).", "--pause-for-annotation/--oracle")] = None,
    val: Annotated[Path | None, _opt("Dataset whose val split is evaluated each epoch "
                                     "(default: --data's own val split). E.g. --val "
                                     "kitti_u.")] = None,
    model: Annotated[str | None, _opt(f"{listed(MODELS)} (default minkunet). E.g. --model "
                                      "spvcnn.")] = None,
    width: Annotated[float | None, _opt("Channel width multiplier (default 1.0; 0.5 or 0.25 "
                                        "for CPU). E.g. --width 0.5.")] = None,
    range_rows: Annotated[int | None, _opt("salsanext: the range image's rows, elevation "
                                           "bins (default 64). E.g. --range-rows 40.")] = None,
    range_cols: Annotated[int | None, _opt("salsanext: the range image's columns, azimuth "
                                           "bins (default 1024). E.g. --range-cols 512.")
                          ] = None,
    fov_up: Annotated[float | None, _opt("salsanext: the top of the vertical field of view, "
                                         "degrees (default 3). E.g. --fov-up 7.")] = None,
    fov_down: Annotated[float | None, _opt("salsanext: the bottom of the vertical field of "
                                           "view, degrees (default -25). E.g. --fov-down "
                                           "-16.")] = None,
    range_knn: Annotated[bool | None, _opt(
        "salsanext: refine each point's prediction from the range image's pixels nearest to "
        "it in range (SalsaNext's k-nearest-neighbour post-processing; default off).",
        "--range-knn/--no-range-knn")] = None,
    outputs: Annotated[str | None, _opt(f"{listed(OUTPUTS)} logits: one per class (default), "
                                        "or with class 0 (ignored) as the official code. "
                                        "E.g. --outputs k+1.")] = None,
    epochs: Annotated[int | None, _opt("Epochs (default: the official 10 for source-only / "
                                       "target-only, 50 for the active settings). E.g. "
                                       "--epochs 20.")] = None,
    batch_size: Annotated[int | None, _opt("Scans per step (default: 16; ada 8, plus 8 "
                                           "source scans). E.g. --batch-size 4.")] = None,
    lr: Annotated[float | None, _opt("Peak learning rate (SGD); default: --lr-per-sample x "
                                     "scans per step x processes. E.g. --lr 0.05.")] = None,
    lr_per_sample: Annotated[float | None, _opt("The official rule's learning rate per scan "
                                                "of a step (default 0.01: 0.16 at batch 16). "
                                                "E.g. --lr-per-sample 0.005.")] = None,
    finetune_lr_factor: Annotated[float | None, _opt(
        "ASFDA / ADA: a factor on the peak learning rate of the fine-tuning of the source "
        "model (default 1, the official rule; pcal's experiments use 0.1). E.g. "
        "--finetune-lr-factor 0.1.")] = None,
    schedule: Annotated[str | None, _opt(f"{listed(SCHEDULES)}: one warm-up epoch, then "
                                         "cosine (official, the default: from and down to "
                                         "0.001 x lr). E.g. --schedule cosine-to-zero.")
                        ] = None,
    loss: Annotated[str | None, _opt(f"{listed(LOSSES)} (default ce+lovasz). E.g. --loss ce.")
                    ] = None,
    loss_on: Annotated[str | None, _opt(f"{listed(LOSS_ON)}: the loss on every point "
                                        "(default) or on each training voxel's first point "
                                        "(the official code). E.g. --loss-on voxels.")] = None,
    label_smoothing: Annotated[float | None, _opt("Label smoothing of the cross-entropy "
                                                  "(default 0.1). E.g. --label-smoothing 0.")
                               ] = None,
    clip_grad_norm: Annotated[float | None, _opt("Clip the gradients' norm to this (default "
                                                 "10; 0: no clipping). E.g. --clip-grad-norm "
                                                 "0.")] = None,
    voxel_size: Annotated[float | None, _opt("Training grid in metres (default 0.05; the "
                                             "selection grid is --select-voxel-size). E.g. "
                                             "--voxel-size 0.1.")] = None,
    device: Annotated[str | None, _opt(f"{listed(DEVICES)} (default auto: cuda where there "
                                       "is one). E.g. --device cuda.")] = None,
    amp: Annotated[bool | None, _opt("Mixed precision (float16 on CUDA, bfloat16 on CPU; "
                                     "default off).", "--amp/--no-amp")] = None,
    seed: Annotated[int | None, _opt("Seed of weights, order and augmentation (default 0). "
                                     "E.g. --seed 1.")] = None,
    workers: Annotated[int | None, _opt("Data-loader processes (default 0). E.g. --workers "
                                        "2.")] = None,
    voxel_features: Annotated[str | None, _opt(f"{listed(VOXEL_FEATURES)}: a training "
                                               "voxel's features are its points' mean "
                                               "(default) or its first point's (the official "
                                               "code). E.g. --voxel-features first.")] = None,
    augment: Annotated[bool | None, _opt("Random rotation, scaling, flips and translation of "
                                         "training scans (default on).",
                                         "--augment/--no-augment")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out from last.pt "
                                         "(alone, its config.json gives the options; a larger "
                                         "--epochs extends a finished run). E.g. --out run "
                                         "--resume --epochs 20.")] = False,
    nproc: Annotated[int, typer.Option(min=1, help="Processes (DistributedDataParallel: gloo "
                                       "on CPU, nccl on CUDA); launches torchrun. E.g. "
                                       "--nproc 2.")] = 1,
) -> None:
    """Train a MinkUNet / SPVCNN / SalsaNext / PolarNet: fully supervised (Source-only, Target-only) or actively (AL, ASFDA, ADA: rounds of voxel selection and labelling), from options or a run config."""  # noqa: E501
    from pcal.train.config import command_config
    from pcal.train.loop import fit

    if nproc > 1 and "WORLD_SIZE" not in os.environ:
        raise typer.Exit(_launch_torchrun(nproc))
    options = {k: v for k, v in locals().items() if k in OPTIONS and v is not None}
    if point_cap is not None:
        options["point_cap"] = check_point_cap("--point-cap", point_cap)
    cfg = command_config(config, resume, options)
    out = Path(cfg.out)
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
                      f"{metrics['queries']}. Label them in the browser with pcal annotate "
                      f"--data {cfg.data.root} --store {store} --serve (or import a labelling "
                      "tool's files with --import DIR), then run the same pcal train command "
                      "with --resume.")
        return
    console.print(run_summary(out, metrics))


def run_summary(out: Path, metrics: dict) -> Table:
    """The last epoch of a run as a short table (mIoU in per cent, as the epoch lines)."""
    table = Table("", "", title=f"Run in {out}: last.pt, best.pt, metrics.jsonl",
                  show_header=False)
    table.add_row("epochs", str(metrics.get("epoch", 0)))
    if "loss" in metrics:
        table.add_row("last loss", f"{metrics['loss']:.4f}")
    if metrics.get("val_miou") is not None:
        table.add_row("val mIoU", f"{100 * metrics['val_miou']:.1f}%")
    if "round" in metrics:
        r = metrics["round"]
        label = strategy_label(r["strategy"], r["reduce"])
        table.add_row("rounds", f"{r['round']} ({label}, {r['mode']})")
        table.add_row("labelled", f"{r['annotated_voxels']:,} voxels, "
                      f"{100 * r['labelled_share']:.3f}% of the points")
    return table


def _launch_torchrun(nproc: int) -> int:
    """Run this same command under torchrun with ``nproc`` processes, the threads chosen for
    this command shared out among them (a process would count its siblings as busy);
    returns the exit code."""
    from pcal import threads

    args, skip = [], False
    for arg in sys.argv[1:]:
        if skip or arg.startswith(("--nproc=", "--threads=")):
            skip = False
            continue
        if arg in ("--nproc", "--threads"):
            skip = True
            continue
        args.append(arg)
    per_process = str(max(1, threads.current() // nproc))
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc_per_node={nproc}", "-m", "cli.main", *args]
    env = {**os.environ, "PCAL_THREADS": per_process, "OMP_NUM_THREADS": per_process}
    return subprocess.run(command, env=env).returncode


def iou_table(evaluation, title: str) -> Table:
    """Per-class IoU (n/a where a class is in neither truth nor prediction) and mIoU."""
    table = Table("class", "IoU %", title=title)
    for name, iou in zip(evaluation.class_names, evaluation.ious):
        table.add_row(name, "n/a" if iou != iou else f"{100 * iou:.1f}")
    table.add_row("[bold]mIoU[/]", f"[bold]{100 * evaluation.miou:.1f}[/]")
    return table


@app.command("evaluate", epilog="Examples: pcal evaluate --checkpoint runs/src/best.pt "
                               "--data kitti_u --split val --out preds --json eval.json; "
                               "pcal evaluate --pred preds --data kitti_u --split val")
@reports_errors
def evaluate_cmd(
    data: Annotated[Path, typer.Option(help="Converted dataset with ground truth. E.g. "
                                       "--data kitti_u.")],
    checkpoint: Annotated[Path | None, typer.Option(help="A checkpoint of pcal train. E.g. "
                                                    "--checkpoint runs/src/best.pt.")] = None,
    pred: Annotated[Path | None, typer.Option(help="Or score saved predictions instead: "
                                              "PRED/SS/NNNNNN.label (pcal predict) or "
                                              "PRED/sequences/SS/predictions/NNNNNN.label "
                                              "(pcal evaluate --out). E.g. --pred preds.")
                    ] = None,
    native: Annotated[bool, typer.Option(help="--pred holds the dataset's raw ids (pcal "
                                         "predict --native, evaluate --out), not unified "
                                         "ids.")] = False,
    split: Annotated[str, typer.Option(help="Split to evaluate. E.g. --split val.")] = "val",
    out: Annotated[Path | None, typer.Option(help="Also write native predictions (raw ids) "
                                             "as OUT/sequences/SS/predictions/NNNNNN.label. "
                                             "E.g. --out preds.")] = None,
    device: _DEVICE = "auto",
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the result as "
                                                  "JSON here. E.g. --json eval.json.")] = None,
) -> None:
    """Evaluate a checkpoint on a split: confusion matrix, per-class IoU and mIoU over all points."""  # noqa: E501
    from pcal.datasets.unified import UnifiedDataset
    from pcal.fileio import atomic_write_text
    from pcal.train.evaluation import evaluate_checkpoint, evaluate_predictions

    if (checkpoint is None) == (pred is None):
        raise OptionError("--checkpoint", "give --checkpoint or --pred (one of them)")
    if pred is not None and out is not None:
        raise OptionError("--out", "writes a checkpoint's predictions; --pred has them already")
    progress, advance = counting_progress("evaluating", len(UnifiedDataset(data).scan_ids(split)))
    with progress:
        result = (evaluate_checkpoint(checkpoint, data, split, device, out, on_scan=advance)
                  if pred is None else
                  evaluate_predictions(data, split, pred, native, on_scan=advance))
    if json_out is not None:  # first: a closed pipe on stdout must not lose it
        atomic_write_text(json_out, json.dumps(result.to_dict(), indent=2))
    console.print(iou_table(result, f"{data} {split} ({counted(result.scans, 'scan')})"))
    missing = [n for n, v in zip(result.class_names, result.ious) if v != v]
    if missing:
        console.print(f"n/a (in neither ground truth nor predictions, left out of the mean): "
                      f"{', '.join(missing)}; with them as 0, as the official code counts, "
                      f"mIoU is {100 * result.miou_absent_as_zero:.1f}")


@app.command("predict", epilog="Example: pcal predict --checkpoint runs/src/best.pt "
                              "kitti/sequences/08 --out preds --native --save-probs")
@reports_errors
def predict_cmd(
    inputs: Annotated[list[Path], typer.Argument(help="Unlabelled scans: .bin (x4 or x5), "
                                                 ".ply, .pcd, .npy files, or folders of them "
                                                 "(searched recursively). E.g. scans/*.pcd "
                                                 "or kitti/sequences.")],
    checkpoint: Annotated[Path, typer.Option(help="A checkpoint of pcal train. E.g. "
                                             "--checkpoint runs/src/best.pt.")],
    out: Annotated[Path, typer.Option(help="Output folder: KEY.label per scan, KEY = SS/NNNNNN "
                                      "for a KITTI layout, else the path below the input "
                                      "folder. E.g. --out preds.")],
    pattern: Annotated[str, typer.Option(help="In folders, the file names to read. E.g. "
                                         "--pattern '*.pcd'.")] = "*",
    native: Annotated[bool, typer.Option(help="Write the training dataset's raw ids instead "
                                         "of unified train ids.")] = False,
    save_probs: Annotated[bool, typer.Option(help="Also write KEY.probs.npy, (N, C) float32 "
                                             "class probabilities (what pcal select --probs "
                                             "OUT reads).")] = False,
    device: _DEVICE = "auto",
) -> None:
    """Predict per-point classes of unlabelled scans (no labels needed)."""
    from pcal.train.predict import find_inputs, predict_files

    scans = find_inputs(inputs, pattern)
    progress, advance = counting_progress("predicting", len(scans))
    with progress:
        written = predict_files(checkpoint, scans, out, native=native, save_probs=save_probs,
                                device=device, on_file=lambda _: advance())
    console.print(f"Wrote {counted(len(written), 'file')} to {out}")


@app.command("convert-checkpoint", epilog="Example: pcal convert-checkpoint old/best.pt "
                                          "--out best.pt")
@reports_errors
def convert_checkpoint_cmd(
    checkpoint: Annotated[Path, typer.Argument(help="A checkpoint of an older pcal (format 1). "
                                               "Reading it runs the Python code a pickle may "
                                               "carry: convert only files you trust. E.g. "
                                               "old/best.pt.")],
    out: Annotated[Path, typer.Option(help="Where to write it in the current format (read "
                                      "without running code). E.g. --out best.pt.")],
) -> None:
    """Rewrite an older pcal checkpoint (its RNG state pickled) in the current format."""
    from pcal.train.checkpoint import convert_legacy

    if out.resolve() == checkpoint.resolve():
        raise OptionError("--out", "must be another file than the checkpoint")
    convert_legacy(checkpoint, out)
    console.print(f"Wrote {out} (format 2: pcal reads it without running code from it)")
