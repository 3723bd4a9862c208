"""``pcal demo``: the whole pipeline on simulated data, with no arguments.

Simulate a synthetic source and a kitti64 target, convert both with ``syn2kitti``, pretrain a
small model on the source, run ASFDA with VCD for 5 rounds of 1 voxel per scan, train a brief
Target-only model, evaluate all three on the target's val split (and on the real SemanticKITTI
scan where it is beside the repository), render an error map and a category-frequency plot,
and print the results table.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from cli.common import console, counting_progress, reports_errors
from pcal.errors import OptionError

app = typer.Typer()



@dataclass(frozen=True)
class Preset:
    """How big the demo runs."""

    source_scans: int
    target_scans: int
    width: float
    voxel_size: float
    pretrain_epochs: int
    asfda_epochs: int
    target_epochs: int
    batch_size: int
    lr: float = 0.05
    finetune_lr: float = 0.002  # ASFDA starts from a trained model: a gentler rate


PRESETS = {
    "default": Preset(source_scans=8, target_scans=8, width=0.25, voxel_size=0.2,
                      pretrain_epochs=12, asfda_epochs=10, target_epochs=10, batch_size=1),
    "quick": Preset(source_scans=2, target_scans=4, width=0.25, voxel_size=0.2,
                    pretrain_epochs=2, asfda_epochs=5, target_epochs=2, batch_size=1),
}


def _simulate_and_convert(out: Path, preset: Preset) -> tuple[Path, Path]:
    from pcal.datasets.classmaps import TASKS
    from pcal.datasets.convert import convert
    from pcal.sim.simulate import simulate

    made = []
    for sensor, fmt, scans, side in (("synthetic", "synlidar", preset.source_scans, "source"),
                                     ("kitti64", "semantickitti", preset.target_scans,
                                      "target")):
        progress, advance = counting_progress(f"simulating {sensor}", scans)
        with progress:
            simulate(out / "native" / sensor, sensor, scans, sequences=2, on_scan=advance)
        convert(out / "native" / sensor, out / f"{sensor}_u", fmt, TASKS["syn2kitti"],
                side=side, overwrite=True)
        made.append(out / f"{sensor}_u")
    return made[0], made[1]


def _train(cfg, title: str) -> dict:
    """Train (or, where an earlier demo in the same folder stopped, finish) one setting."""
    from pcal.train.loop import fit

    resume = (Path(cfg.out) / "last.pt").exists()
    progress, advance = counting_progress(f"training {title}", cfg.epochs)
    with progress:
        return fit(cfg, resume=resume, on_epoch=lambda m: advance())


def run_demo(out: Path, preset: Preset) -> dict:
    """Run the pipeline into ``out``; returns the results (also written to results.json)."""
    import torch

    from pcal.datasets.real import convert_real_semantickitti
    from pcal.datasets.unified import UnifiedDataset
    from pcal.render.frequency import frequency_groups, render_frequency
    from pcal.render.scans import error_panel, render
    from pcal.select.store import LabelStore
    from pcal.train.checkpoint import load_checkpoint, model_from_checkpoint
    from pcal.train.config import TrainConfig
    from pcal.train.inference import evaluate_checkpoint, predict_logits

    start = time.perf_counter()
    source, target = _simulate_and_convert(out, preset)
    common = dict(width=preset.width, voxel_size=preset.voxel_size, batch_size=preset.batch_size)
    runs = out / "runs"
    configs = {
        "Source-only": TrainConfig("source-only", str(source), str(runs / "source-only"),
                                   val=str(target), epochs=preset.pretrain_epochs,
                                   lr=preset.lr, **common),
        "ASFDA-VCD": TrainConfig("asfda", str(target), str(runs / "asfda-vcd"),
                                 epochs=preset.asfda_epochs, strategy="vcd", budget=5,
                                 per_round=1, rounds_every=1,
                                 init=str(runs / "source-only" / "last.pt"),
                                 lr=preset.finetune_lr, **common),
        "Target-only": TrainConfig("target-only", str(target), str(runs / "target-only"),
                                   epochs=preset.target_epochs, lr=preset.lr, **common),
    }
    for title, cfg in configs.items():
        _train(cfg, title)
    real = convert_real_semantickitti(out / "real_kitti_u")
    results = {"preset": asdict(preset), "settings": {}}
    for title, cfg in configs.items():
        checkpoint = Path(cfg.out) / "last.pt"
        row = {"val_miou": evaluate_checkpoint(checkpoint, target, "val").miou}
        if real is not None:
            row["real_scan_miou"] = evaluate_checkpoint(checkpoint, real, "train").miou
        results["settings"][title] = row
    store = LabelStore(runs / "asfda-vcd" / "labels")
    totals = store.index["totals"]
    results["labelled_share"] = totals["labelled_share"]
    results["voxels_per_scan"] = totals["voxels_per_scan"]

    dataset = UnifiedDataset(target)
    scan_id = dataset.scan_ids("val")[0]
    scan = dataset.load(scan_id)
    panels = []
    cpu = torch.device("cpu")
    for title, cfg in configs.items():
        model = model_from_checkpoint(load_checkpoint(Path(cfg.out) / "last.pt"), cpu)
        pred = predict_logits(model, scan.points, preset.voxel_size, cpu).argmax(1).numpy() + 1
        panels.append(error_panel(scan.points[:, :3], scan.labels, pred, title))
    images = out / "images"
    render(panels, images / "error_map.png", size=(1800, 650), extent=35)
    m = dataset.manifest
    groups = frequency_groups(m.point_counts["train"], [totals["class_counts"]], m.class_names)
    render_frequency(m.class_names, groups, ["whole target train split", "ASFDA-VCD queries"],
                     images / "frequency.png", log=True)
    results["images"] = [str(images / "error_map.png"), str(images / "frequency.png")]
    results["seconds"] = round(time.perf_counter() - start, 1)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    return results


def print_results(results: dict) -> None:
    """The results table."""
    target_only = results["settings"]["Target-only"]["val_miou"]
    has_real = "real_scan_miou" in results["settings"]["Source-only"]
    table = Table("setting", "target val mIoU %", "% of Target-only",
                  *(["real SemanticKITTI scan mIoU %"] if has_real else []),
                  title="pcal demo: synthetic -> kitti64 (simulated), 19 classes")
    for title, row in results["settings"].items():
        share = 100 * row["val_miou"] / target_only if target_only > 0 else float("nan")
        table.add_row(title, f"{100 * row['val_miou']:.1f}", f"{share:.0f}",
                      *([f"{100 * row['real_scan_miou']:.1f}"] if has_real else []))
    console.print(table)
    console.print(f"ASFDA-VCD labelled {results['voxels_per_scan']:.0f} voxels per scan, "
                  f"{100 * results['labelled_share']:.3f}% of the target's training points. "
                  f"Images: {', '.join(results['images'])}. {results['seconds']:.0f} s in all.")


@app.command("demo", epilog="Example: pcal demo --out demo_out")
@reports_errors
def demo_cmd(
    out: Annotated[Path | None, typer.Option(help="Keep everything the demo makes in this "
                                             "folder, e.g. --out demo_out (default: a "
                                             "temporary folder, removed at the end).")] = None,
    quick: Annotated[bool, typer.Option(help="A tiny run (about a minute) that exercises every "
                                        "stage.")] = False,
) -> None:
    """Run the whole pipeline on simulated data: pretrain on a synthetic source, ASFDA with VCD on a kitti64 target (5 rounds of 1 voxel per scan), evaluate, render, and print the results."""  # noqa: E501
    preset = PRESETS["quick" if quick else "default"]
    if out is not None:
        marker = out / "demo.json"  # a demo folder: an interrupted demo continues in it
        if out.exists() and any(out.iterdir()) and not marker.exists():
            raise OptionError(out, "is not empty and holds no demo run; choose another --out")
        if marker.exists() and json.loads(marker.read_text()) != asdict(preset):
            raise OptionError(out, "holds a demo run with another preset; choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps(asdict(preset), indent=2))
        print_results(run_demo(out, preset))
        console.print(f"Everything the demo made is in {out}")
        return
    with tempfile.TemporaryDirectory(prefix="pcal-demo-") as tmp:
        results = run_demo(Path(tmp), preset)
        results["images"] = [p.replace(tmp, "<temporary folder>") for p in results["images"]]
        print_results(results)
        console.print("Pass --out DIR to keep the images and the runs.")
