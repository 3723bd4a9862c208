"""Data commands: ``pcal convert``, ``pcal info``, ``pcal classmap``."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer
import yaml
from rich.progress import (
    BarColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeRemainingColumn,
    TransferSpeedColumn,
)
from rich.table import Table

from cli.common import console, counted, listed, reports_errors, split_list
from pcal.datasets.classmaps import RAW_CLASSES, TASKS, ClassMap, get_task, load_class_map
from pcal.datasets.convert import ConversionSummary, convert
from pcal.datasets.formats import FORMATS
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.fileio import atomic_write_text

app = typer.Typer()

_FORMATS = listed(FORMATS)
_TASKS = listed(TASKS)


def resolve_class_map(task: str | None, map_file: Path | None) -> ClassMap:
    """The class map from ``--task`` or ``--map`` (exactly one of them)."""
    if (task is None) == (map_file is None):
        raise OptionError("--task", "give either --task TASK or --map FILE")
    return get_task(task) if task is not None else load_class_map(map_file)


@app.command("convert", epilog="Example: pcal convert --data /data/SemanticKITTI --out kitti_u "
                              "--format semantickitti --task syn2kitti --side target")
@reports_errors
def convert_cmd(
    data: Annotated[Path, typer.Option(help="Native dataset folder (holding sequences/, or "
                                       "nuScenes' samples/ and lidarseg/). E.g. --data "
                                       "/data/SemanticKITTI.")],
    out: Annotated[Path, typer.Option(help="Output folder for the unified layout: new, empty, "
                                      "or (with --overwrite) an earlier conversion. E.g. "
                                      "--out kitti_u.")],
    format: Annotated[str, typer.Option("--format", "-f", help=f"Native format: {_FORMATS}. "
                                        "E.g. --format nuscenes.")],
    task: Annotated[str | None, typer.Option(help=f"Built-in task: {_TASKS}. "
                                             "E.g. --task syn2kitti.")] = None,
    side: Annotated[str | None, typer.Option(help="Which side of the task SRC is: source or "
                                             "target. Inferred where the format is on one "
                                             "side only. E.g. --side target.")] = None,
    map_file: Annotated[Path | None, typer.Option("--map", help="A class map YAML instead "
                                                  "of --task (see pcal classmap --yaml). E.g. "
                                                  "--map my_map.yaml.")] = None,
    sequences: Annotated[str | None, typer.Option(help="Only these sequences (or nuScenes "
                                                  "scenes), by name, comma-separated. E.g. "
                                                  "--sequences 00,08.")] = None,
    pairs: Annotated[Path | None, typer.Option(help="nuScenes without json tables: a CSV of "
                                               "scan_path,label_path rows relative to --data. "
                                               "E.g. --pairs pairs.csv.")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Scans converted in parallel. E.g. "
                                         "--workers 4.")] = 1,
    seed: Annotated[int, typer.Option(help="Seed of the 10%-per-sequence val split of formats "
                                      "without a split convention (SynLiDAR). E.g. --seed 0.")
                    ] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an earlier conversion in OUT.")
                         ] = False,
    raw_intensity: Annotated[bool, typer.Option(help="Keep intensities as the format stores "
                                                "them (nuScenes 0-255, as the official code) "
                                                "instead of scaling them to [0, 1].")] = False,
    copy: Annotated[bool, typer.Option(help="Write every point file, where pcal would "
                                       "hard-link one whose bytes need no change to the "
                                       "source's (a tool that edits a linked file in place "
                                       "edits the source dataset).")] = False,
) -> None:
    """Convert a native dataset (SemanticKITTI, SemanticPOSS, SynLiDAR, nuScenes-lidarseg) into pcal's unified layout with a task's class map."""  # noqa: E501
    class_map = resolve_class_map(task, map_file)
    progress = Progress(TextColumn("converting"), BarColumn(), TaskProgressColumn(),
                        TransferSpeedColumn(), TimeRemainingColumn(), console=console,
                        transient=True)
    bar = progress.add_task("convert", total=None)

    def on_plan(scans: int, nbytes: int) -> None:  # the plan is checked: show the bar
        progress.update(bar, total=nbytes)
        progress.start()

    try:
        summary = convert(
            data, out, format, class_map, side=side, sequences=split_list(sequences),
            pairs=pairs, workers=workers, seed=seed, overwrite=overwrite,
            raw_intensity=raw_intensity, copy=copy,
            on_plan=on_plan, on_scan=lambda nbytes: progress.advance(bar, nbytes),
        )
    finally:
        if progress.live.is_started:
            progress.stop()
    print_summary(summary)


HARD_LINKS = ("A hard link is the source's file itself (no disk used): a tool that edits it in "
              "place edits the source dataset. pcal convert --copy writes copies.")


def print_summary(summary: ConversionSummary) -> None:
    """Print a conversion summary as rich tables."""
    mb_per_s = summary.bytes_read / 1e6 / max(summary.seconds, 1e-9)
    total = sum(summary.scans.values())
    console.print(f"[bold]Converted[/] {counted(total, 'scan')}, "
                  f"{summary.points:,} points into {summary.out} "
                  f"({summary.bytes_read / 1e6:.1f} MB in {summary.seconds:.2f} s, "
                  f"{mb_per_s:.0f} MB/s)")
    console.print("Scans per split: " + ", ".join(f"{k} {v}" for k, v in summary.scans.items()))
    console.print(f"Point files: {total - summary.linked_scans:,} written, "
                  f"{summary.linked_scans:,} hard links to the source's files")
    if summary.linked_scans:
        console.print(f"[yellow]{HARD_LINKS}[/]")
    console.print(class_table("Points per class", summary.point_counts()))
    if summary.unknown_ids:
        ids = ", ".join(f"{k} ({v:,} points)" for k, v in sorted(summary.unknown_ids.items()))
        console.print(f"[yellow]Raw ids the format does not define (mapped to ignored):[/] {ids}")
    if summary.intensity_clipped:
        console.print(f"[yellow]Intensities outside [0, 1] after scaling, clipped:[/] "
                      f"{summary.intensity_clipped:,} points")
    if summary.skipped:
        table = Table("skipped", "why", title=f"Skipped ({len(summary.skipped)})")
        for path, why in summary.skipped[:20]:
            table.add_row(path, why)
        if len(summary.skipped) > 20:
            table.add_row(f"... and {len(summary.skipped) - 20} more", "")
        console.print(table)


def class_table(title: str, point_counts: dict[str, dict[str, int]]) -> Table:
    """A table of points per class (rows) and split (columns), with each split's share."""
    splits = list(point_counts)
    table = Table("class", *(f"{s}" for s in splits), *(f"{s} %" for s in splits), title=title)
    names = list(next(iter(point_counts.values()))) if point_counts else []
    totals = {s: max(sum(point_counts[s].values()), 1) for s in splits}
    for name in names:
        counts = [point_counts[s][name] for s in splits]
        shares = [f"{100 * c / totals[s]:.2f}" for c, s in zip(counts, splits)]
        table.add_row(name, *(f"{c:,}" for c in counts), *shares)
    return table


@app.command("info", epilog="Example: pcal info --data kitti_u --json kitti_u.json")
@reports_errors
def info_cmd(
    data: Annotated[Path, typer.Option(help="A dataset made by pcal convert. E.g. --data "
                                       "kitti_u.")],
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the manifest as "
                                                  "JSON here. E.g. --json kitti_u.json.")
                        ] = None,
) -> None:
    """Print the manifest and per-split, per-class statistics of a converted dataset."""
    ds = UnifiedDataset(data)
    m = ds.manifest
    if json_out is not None:  # first: a closed pipe on stdout must not lose it
        atomic_write_text(json_out, json.dumps(asdict(m), indent=2))
    facts = Table(show_header=False, title=f"{data}")
    for key in ("dataset", "source_format", "source_path", "task", "side", "intensity_scale",
                "seed"):
        facts.add_row(key, str(getattr(m, key)))
    facts.add_row("classes", f"{m.num_classes}: {', '.join(m.class_names)}")
    for split, seqs in m.splits.items():
        on_disk = len(ds.scan_ids(split))
        note = "" if on_disk == m.scan_counts.get(split) else \
            f" [red](manifest says {m.scan_counts.get(split)})[/]"
        facts.add_row(f"split {split}",
                      f"{counted(on_disk, 'scan')}{note}; sequences {', '.join(seqs)}")
    linked = ds.hard_linked_scans()
    facts.add_row("point files", f"{linked:,} of {counted(len(ds.scan_ids()), 'scan')} hard "
                                 "links (shared with another dataset)")
    console.print(facts)
    if linked:
        console.print(f"[yellow]{HARD_LINKS}[/]")
    console.print(class_table("Points per class", m.point_counts))


@app.command("classmap", epilog="Example: pcal classmap syn2kitti --yaml > my_map.yaml")
@reports_errors
def classmap_cmd(
    task: Annotated[str, typer.Argument(help=f"Built-in task: {_TASKS}.")],
    as_yaml: Annotated[bool, typer.Option("--yaml", help="Print the map as YAML, the shape "
                                          "that --map reads (a template for your own).")
                       ] = False,
) -> None:
    """Show a built-in task's classes and which raw ids of each side map to them."""
    cm = get_task(task)
    if as_yaml:
        print(yaml.safe_dump(cm.to_dict(), sort_keys=False, default_flow_style=None), end="")
        return
    src_names, tgt_names = RAW_CLASSES[cm.source_format], RAW_CLASSES[cm.target_format]
    table = Table("id", "class", "colour (RGB)", f"source: {cm.source_format}",
                  f"target: {cm.target_format}", title=f"task {cm.task}")
    for row in cm.to_dict()["classes"]:
        r, g, b = row["color"]
        table.add_row(str(row["id"]), row["name"], f"[rgb({r},{g},{b})]■[/] {r},{g},{b}",
                      ", ".join(f"{i} {src_names[i]}" for i in row["source"]),
                      ", ".join(f"{i} {tgt_names[i]}" for i in row["target"]))
    table.add_row("0", "ignored", "128,128,128", "everything else", "everything else")
    console.print(table)
