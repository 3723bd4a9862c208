"""``pcal demo``: the whole pipeline on simulated data, with no arguments.

Simulate a synthetic source and a kitti64 target, convert both with ``syn2kitti``, pretrain a
small model on the source, run ASFDA with VCD for 5 rounds of 1 voxel per scan, train a brief
Target-only model, evaluate all three on the target's val split (and on the real SemanticKITTI
scan given with ``--real-data``), render an error map and a category-frequency plot,
and print the results table.
"""

from __future__ import annotations

import contextlib
import json
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from cli.common import console, counting_progress, reports_errors
from pcal.errors import BadFileError, OptionError

if TYPE_CHECKING:
    from pcal.experiments import Scale

app = typer.Typer()


#: The demo's sizes, as arguments of :class:`pcal.experiments.Scale`.
PRESETS = {
    "default": dict(source_scans=8, target_scans=8, width=0.25, voxel_size=0.2,
                    source_epochs=12, target_epochs=10, active_epochs=10, rounds_every=1,
                    batch_size=1),
    "quick": dict(source_scans=2, target_scans=4, width=0.25, voxel_size=0.2,
                  source_epochs=2, target_epochs=2, active_epochs=5, rounds_every=1,
                  batch_size=1),
}
TASK = "synthetic->kitti64"
CELLS = ("Source-only", "ASFDA-VCD", "Target-only")


@contextlib.contextmanager
def _bar(what: str, total: int) -> Iterator[Callable[[], None]]:
    progress, advance = counting_progress(what, total)
    with progress:
        yield advance


def run_demo(out: Path, preset: Scale, real_data: Path | None = None) -> dict:
    """Run the pipeline into ``out``; returns the results (also written to results.json)."""
    from pcal.datasets.unified import UnifiedDataset
    from pcal.experiments import (
        cell_config,
        convert_real_target,
        final_miou,
        make_task_data,
        run_cell,
    )
    from pcal.render.frequency import frequency_groups, render_frequency
    from pcal.render.scans import error_panel, render
    from pcal.select.store import LabelStore
    from pcal.train.checkpoint import LAST
    from pcal.train.predictor import Predictor

    start = time.perf_counter()
    data = make_task_data(out, TASK, preset, stage=_bar)
    configs = {cell: cell_config(cell, data, out / "runs", preset) for cell in CELLS}
    for cell, cfg in configs.items():
        run_cell(cfg, cell, stage=_bar)
    real = convert_real_target(real_data, TASK, out / "real_kitti_u")
    results = {"preset": asdict(preset), "settings": {}}
    for cell, cfg in configs.items():
        row = {"val_miou": final_miou(cfg, data.target, "val")}
        if real is not None:
            row["real_scan_miou"] = final_miou(cfg, real, "train")
        results["settings"][cell] = row
    totals = LabelStore(Path(configs["ASFDA-VCD"].out) / "labels").totals
    results["labelled_share"] = totals["labelled_share"]
    results["voxels_per_scan"] = totals["voxels_per_scan"]

    dataset = UnifiedDataset(data.target)
    scan = dataset.load(dataset.scan_ids("val")[0])
    panels = [error_panel(scan.points[:, :3], scan.labels,
                          Predictor.load(Path(cfg.out) / LAST).labels(scan), cell)
              for cell, cfg in configs.items()]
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
                  + (f"Images: {', '.join(results['images'])}. " if results["images"] else "")
                  + f"{results['seconds']:.0f} s in all.")


@app.command("demo", epilog="Example: pcal demo --out demo_out")
@reports_errors
def demo_cmd(
    out: Annotated[Path | None, typer.Option(help="Keep everything the demo makes in this "
                                             "folder, e.g. --out demo_out (default: a "
                                             "temporary folder, removed at the end).")] = None,
    quick: Annotated[bool, typer.Option(help="A tiny run (about a minute) that exercises every "
                                        "stage.")] = False,
    real_data: Annotated[Path | None, typer.Option(
        envvar="PCAL_REAL_DATA", help="A folder holding real scans in semantickitti/ (KITTI "
                                      "layout): the models are also evaluated on them. E.g. "
                                      "--real-data ../shared/data/real.")] = None,
) -> None:
    """Run the whole pipeline on simulated data: pretrain on a synthetic source, ASFDA with VCD on a kitti64 target (5 rounds of 1 voxel per scan), evaluate, render, and print the results."""  # noqa: E501
    from pcal.experiments import Scale

    preset = Scale(**PRESETS["quick" if quick else "default"])
    if real_data is not None and not real_data.is_dir():
        raise BadFileError(real_data, "no such folder of real scans (--real-data)")
    if out is not None:
        marker = out / "demo.json"  # a demo folder: an interrupted demo continues in it
        if out.exists() and any(out.iterdir()) and not marker.exists():
            raise OptionError(out, "is not empty and holds no demo run; choose another --out")
        if marker.exists() and json.loads(marker.read_text()) != asdict(preset):
            raise OptionError(out, "holds a demo run with another preset; choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps(asdict(preset), indent=2))
        print_results(run_demo(out, preset, real_data))
        console.print(f"Everything the demo made is in {out}")
        return
    with tempfile.TemporaryDirectory(prefix="pcal-demo-") as tmp:
        results = run_demo(Path(tmp), preset, real_data)
        results["images"] = []  # in the temporary folder, removed now
        print_results(results)
        console.print("Pass --out DIR to keep the images and the runs.")
