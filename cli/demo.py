"""``pcal demo``: the whole pipeline on simulated data, with no arguments
(:mod:`pcal.experiments.demo`)."""

from __future__ import annotations

import contextlib
import json
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from cli.common import console, counting_progress, reports_errors
from pcal.errors import BadFileError, OptionError
from pcal.fileio import atomic_write_text

app = typer.Typer()


@contextlib.contextmanager
def _bar(what: str, total: int) -> Iterator[Callable[[], None]]:
    progress, advance = counting_progress(what, total)
    with progress:
        yield advance


def print_results(results: dict) -> None:
    """The results table."""
    target_only = results["settings"]["Target-only"]
    has_real = "real_scan_miou" in results["settings"]["Source-only"]
    table = Table("setting", "optimizer steps", "target val mIoU %",
                  "% of Target-only (same steps)",
                  *(["real SemanticKITTI scan mIoU %"] if has_real else []),
                  title="pcal demo: synthetic -> kitti64 (simulated), 19 classes")
    for title, row in results["settings"].items():
        share = (100 * row["val_miou"] / target_only["val_miou"] if target_only["val_miou"] > 0
                 else float("nan"))
        table.add_row(title, f"{row['steps']:,}", f"{100 * row['val_miou']:.1f}", f"{share:.0f}",
                      *([f"{100 * row['real_scan_miou']:.1f}"] if has_real else []))
    console.print(table)
    console.print(f"ASFDA-vcd labelled {results['voxels_per_scan']:.0f} voxels per scan, "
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
    """Run the whole pipeline on simulated data: pretrain on a synthetic source, ASFDA with VCD on a kitti64 target (5 rounds of 1 voxel per scan), a Target-only model of the same steps, evaluate, render, and print the results."""  # noqa: E501
    from pcal.experiments.demo import PRESETS, run_demo

    preset = PRESETS["quick" if quick else "default"]
    if real_data is not None and not real_data.is_dir():
        raise BadFileError(real_data, "no such folder of real scans (--real-data)")
    if out is not None:
        marker = out / "demo.json"  # a demo folder: an interrupted demo continues in it
        if out.exists() and any(out.iterdir()) and not marker.exists():
            raise OptionError(out, "is not empty and holds no demo run; choose another --out")
        if marker.exists() and json.loads(marker.read_text()) != asdict(preset):
            raise OptionError(out, "holds a demo run with another preset; choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(marker, json.dumps(asdict(preset), indent=2))
        print_results(run_demo(out, preset, real_data, stage=_bar, on_event=console.print))
        console.print(f"Everything the demo made is in {out}")
        return
    with tempfile.TemporaryDirectory(prefix="pcal-demo-") as tmp:
        results = run_demo(Path(tmp), preset, real_data, stage=_bar, on_event=console.print)
        results["images"] = []  # in the temporary folder, removed now
        print_results(results)
        console.print("Pass --out DIR to keep the images and the runs.")
