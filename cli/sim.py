"""``pcal simulate``: labelled scans from pcal's LiDAR simulator."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from cli.common import console, counted, listed, reports_errors
from pcal.sim.domains import DOMAINS

app = typer.Typer()


@app.command("simulate", epilog="Example: pcal simulate --out sim/kitti64 --sensor kitti64 "
                               "--scans 20 --num-sequences 2 --seed 0")
@reports_errors
def simulate_cmd(
    out: Annotated[Path, typer.Option(help="Output folder: new, empty, or an interrupted run "
                                      "of the same command, which resumes. E.g. --out "
                                      "sim/kitti64.")],
    sensor: Annotated[str, typer.Option(help=f"Sensor and domain: {listed(DOMAINS)}. "
                                        "E.g. --sensor nuscenes32.")],
    scans: Annotated[int, typer.Option(help="Number of scans, spread over the sequences. "
                                       "E.g. --scans 20.")],
    num_sequences: Annotated[int, typer.Option(help="Number of sequences (or nuScenes "
                                               "scenes); with two or more, one is a val "
                                               "sequence. E.g. --num-sequences 2.")] = 1,
    seed: Annotated[int, typer.Option(help="Random seed; the same arguments give "
                                      "byte-identical files on one machine. E.g. --seed 0.")] = 0,
    range_max: Annotated[float | None, typer.Option(help="Maximum range in metres (default: "
                                                    "the sensor's). E.g. --range-max 50.")
                         ] = None,
    workers: Annotated[int, typer.Option(min=1, help="Scans simulated in parallel processes. "
                                         "E.g. --workers 2.")] = 1,
) -> None:
    """Simulate labelled LiDAR scans of street scenes in a dataset's native format (synthetic: SynLiDAR, kitti64: SemanticKITTI, nuscenes32: nuScenes-lidarseg, poss40: SemanticPOSS)."""  # noqa: E501
    from pcal.sim.simulate import simulate  # Open3D loads only for this command

    with Progress(TextColumn("simulating"), BarColumn(), MofNCompleteColumn(),
                  TimeRemainingColumn(), console=console, transient=True) as progress:
        bar = progress.add_task("simulate", total=scans)
        summary = simulate(out, sensor, scans, sequences=num_sequences, seed=seed,
                           range_max=range_max, workers=workers,
                           on_scan=lambda: progress.advance(bar))
    resumed = f" ({summary.resumed} kept from an earlier run)" if summary.resumed else ""
    scans = counted(sum(summary.scans.values()), f"{sensor} scan")
    console.print(f"[bold]Simulated[/] {scans}{resumed}, {summary.points:,} points, "
                  f"{summary.dataset} format, into {out}")
    console.print("Scans per sequence: "
                  + ", ".join(f"{k} {v}" for k, v in summary.scans.items()))
    table = Table("raw class", "points", "%", title="Points per raw class")
    for name, count in summary.class_counts().items():
        table.add_row(name, f"{count:,}", f"{100 * count / summary.points:.2f}")
    console.print(table)
