"""Render commands: ``pcal render-errors``, ``pcal render-scan``, ``pcal render-frequency``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from cli.common import DATA, SCAN, console, listed, reports_errors
from pcal.datasets.unified import UnifiedDataset, read_unified_labels
from pcal.errors import OptionError
from pcal.render.scans import VIEWS, check_png
from pcal.train.config import DEVICES

app = typer.Typer()

_VIEW = Annotated[str, typer.Option(help=f"{listed(VIEWS)} (bird's eye, or behind the "
                                    "sensor). E.g. --view chase.")]
_SIZE = Annotated[str, typer.Option(help="Image size WIDTHxHEIGHT. E.g. --size 1600x900.")]
_POINT_SIZE = Annotated[float, typer.Option(help="Point size in pixels. E.g. --point-size 2.")]
_EXTENT = Annotated[float, typer.Option(help="Metres around the sensor in view. E.g. "
                                        "--extent 40.")]
_DEVICE = Annotated[str, typer.Option(help=f"{listed(DEVICES)}, for --checkpoint inference. "
                                      "E.g. --device cuda.")]
#: What render-scan colours points by.
COLOR_BY = ("gt", "pred", "selection", "intensity", "height")


def predictions(dataset: UnifiedDataset, scan, checkpoint: Path | None, pred: Path | None,
                device: str = "cpu") -> np.ndarray:
    """Unified ids per point from a checkpoint (inference) or a ``.label`` file."""
    if (checkpoint is None) == (pred is None):
        raise OptionError("--pred", "give --checkpoint CKPT or --pred FILE.label for each panel")
    if pred is not None:
        return read_unified_labels(pred, scan.num_points, dataset.manifest.num_classes)
    from pcal.train.predictor import Predictor

    return Predictor.load(checkpoint, device, dataset.manifest.class_names).labels(scan)


def _render(panels, out, view, size, point_size, extent) -> None:
    from pcal.render.scans import parse_size, render

    render(panels, out, view=view, size=parse_size(size), point_size=point_size, extent=extent)
    console.print(f"Wrote {out}")


@app.command("render-errors", epilog="Example: pcal render-errors --data kitti_u --scan "
                                    "08/000000 --checkpoint runs/src/best.pt --title Source-only "
                                    "--checkpoint runs/asfda/best.pt --title ASFDA --out err.png")
@reports_errors
def render_errors_cmd(
    data: DATA,
    scan: SCAN,
    out: Annotated[Path, typer.Option(help="PNG to write. E.g. --out errors.png.")],
    checkpoint: Annotated[list[Path] | None, typer.Option(help="A model to predict with (one "
                                                          "panel each). E.g. --checkpoint "
                                                          "runs/src/best.pt.")] = None,
    pred: Annotated[list[Path] | None, typer.Option(help="Or predictions as .label (unified "
                                                    "ids, as pcal predict writes). E.g. --pred "
                                                    "p.label.")] = None,
    title: Annotated[list[str] | None, typer.Option(help="Panel titles, in order. E.g. --title "
                                                    "ASFDA.")] = None,
    view: _VIEW = "bev", size: _SIZE = "1600x900", point_size: _POINT_SIZE = 2.0,
    extent: _EXTENT = 40.0, device: _DEVICE = "auto",
) -> None:
    """Draw error maps of a scan: correct points blue, wrong red, ignored grey; several predictions side by side."""  # noqa: E501
    from pcal.render.scans import error_panel

    check_png(out)
    dataset = UnifiedDataset(data)
    loaded = dataset.load(scan)
    sources = [(c, None) for c in checkpoint or []] + [(None, p) for p in pred or []]
    if not sources:
        raise OptionError("--pred", "give at least one --checkpoint or --pred")
    titles = list(title or [])
    if titles and len(titles) != len(sources):
        raise OptionError("--title", f"{len(titles)} titles for {len(sources)} panels: give "
                                     "one per --checkpoint / --pred (checkpoints first), or none")
    saved = {p: predictions(dataset, loaded, None, p) for p in pred or []}  # checked first
    panels = []
    for i, (ckpt, label_file) in enumerate(sources):
        labels = saved[label_file] if label_file is not None else \
            predictions(dataset, loaded, ckpt, None, device)
        panels.append(error_panel(loaded.points[:, :3], loaded.labels, labels,
                                  titles[i] if titles else panel_title(ckpt or label_file)))
    _render(panels, out, view, size, point_size, extent)


def panel_title(path: Path) -> str:
    """A panel's default title: the run folder and file, ``asfda/best`` (not ``best``)."""
    path = Path(path)
    name = path.name.removesuffix(".label").removesuffix(".pt")
    return f"{path.parent.name}/{name}" if path.parent.name else name


@app.command("render-scan", epilog="Example: pcal render-scan --data kitti_u --scan 00/000000 "
                                  "--color-by selection --store runs/asfda/labels --boxes "
                                  "--out sel.png")
@reports_errors
def render_scan_cmd(
    data: DATA,
    scan: SCAN,
    out: Annotated[Path, typer.Option(help="PNG to write. E.g. --out scan.png.")],
    color_by: Annotated[str, typer.Option(help=f"{listed(COLOR_BY)}. E.g. --color-by gt.")
                        ] = "gt",
    checkpoint: Annotated[Path | None, typer.Option(help="For --color-by pred. E.g. "
                                                    "--checkpoint runs/src/best.pt.")] = None,
    pred: Annotated[Path | None, typer.Option(help="Or a .label of predictions. E.g. --pred "
                                              "p.label.")] = None,
    store: Annotated[Path | None, typer.Option(help="For --color-by selection: the label "
                                               "store. E.g. --store runs/al/labels.")] = None,
    boxes: Annotated[bool, typer.Option(help="Draw the selected voxels' boxes (from Open3D's "
                                        "VoxelGrid).")] = False,
    view: _VIEW = "bev", size: _SIZE = "1600x900", point_size: _POINT_SIZE = 2.0,
    extent: _EXTENT = 40.0, device: _DEVICE = "auto",
) -> None:
    """Draw a scan coloured by ground truth, by prediction, or by selection (the selected voxels' points in their class colours, the rest grey)."""  # noqa: E501
    from pcal.render.scans import class_panel, selection_panel

    check_png(out)
    dataset = UnifiedDataset(data)
    loaded = dataset.load(scan)
    m = dataset.manifest
    colors = [c["color"] for c in m.classes]
    if color_by == "gt":
        panel = class_panel(loaded.points[:, :3], loaded.labels, m.class_names, colors,
                            f"{scan}: ground truth")
    elif color_by == "pred":
        panel = class_panel(loaded.points[:, :3], predictions(dataset, loaded, checkpoint, pred,
                                                              device),
                            m.class_names, colors, f"{scan}: prediction")
    elif color_by == "selection":
        if store is None:
            raise OptionError("--store", "--color-by selection needs --store DIR")
        panel = selection_panel(dataset, loaded, store, boxes)
    elif color_by in ("intensity", "height"):
        panel = _value_panel(np.asarray(loaded.points), color_by, scan)
    else:
        raise OptionError("--color-by", f"unknown value {color_by!r} (choose "
                                        f"{listed(COLOR_BY)})")
    _render([panel], out, view, size, point_size, extent)


@app.command("render-points", epilog="Example: pcal render-points scans/000123.pcd "
                                    "--checkpoint runs/src/best.pt --color-by pred --out p.png")
@reports_errors
def render_points_cmd(
    points: Annotated[Path, typer.Argument(help="A point file: .bin (x4 or x5), .ply, .pcd, "
                                           ".npy. E.g. scans/000123.pcd.")],
    out: Annotated[Path, typer.Option(help="PNG to write. E.g. --out scan.png.")],
    color_by: Annotated[str, typer.Option(help="intensity, height or pred. E.g. --color-by "
                                          "pred.")] = "height",
    checkpoint: Annotated[Path | None, typer.Option(help="For --color-by pred: a model to "
                                                    "predict with. E.g. --checkpoint "
                                                    "runs/src/best.pt.")] = None,
    pred: Annotated[Path | None, typer.Option(help="Or a .label of unified ids (pcal predict) "
                                              "with --task for the class names. E.g. --pred "
                                              "preds/000123.label.")] = None,
    task: Annotated[str | None, typer.Option(help="The built-in task whose classes --pred "
                                             "holds. E.g. --task syn2kitti.")] = None,
    view: _VIEW = "bev", size: _SIZE = "1600x900", point_size: _POINT_SIZE = 2.0,
    extent: _EXTENT = 40.0, device: _DEVICE = "auto",
) -> None:
    """Draw a point file that is in no converted dataset: coloured by intensity, height, or predicted class."""  # noqa: E501
    from pcal.datasets.pointfile import read_point_file
    from pcal.render.scans import class_panel

    check_png(out)
    scan = read_point_file(points)
    if color_by in ("intensity", "height"):
        panel = _value_panel(scan, color_by, points.name)
    elif color_by == "pred":
        names, colors, labels = _predicted_classes(scan, checkpoint, pred, task, device)
        panel = class_panel(scan[:, :3], labels, names, colors, f"{points.name}: prediction")
    else:
        raise OptionError("--color-by", f"unknown value {color_by!r} (choose intensity, "
                                        "height or pred)")
    _render([panel], out, view, size, point_size, extent)


def _value_panel(points: np.ndarray, color_by: str, name: str):
    """(N, 4) points coloured by ``intensity`` or ``height`` (z, metres)."""
    from pcal.render.scans import value_panel

    values = points[:, 3] if color_by == "intensity" else points[:, 2]
    return value_panel(points[:, :3], values, f"{name}: {color_by}",
                       "" if color_by == "intensity" else " m")


def _predicted_classes(scan: np.ndarray, checkpoint: Path | None, pred: Path | None,
                       task: str | None, device: str):
    """(class names, colours, unified ids per point) from a model or a .label and a task."""
    if (checkpoint is None) == (pred is None):
        raise OptionError("--pred", "--color-by pred needs --checkpoint CKPT or --pred FILE")
    if checkpoint is not None:
        from pcal.train.predictor import Predictor

        predictor = Predictor.load(checkpoint, device)
        return predictor.task.class_names, predictor.task.colors, predictor.labels(scan)
    if task is None:
        raise OptionError("--task", "--pred needs --task, the classes its ids stand for")
    from pcal.datasets.classmaps import get_task

    cm = get_task(task)
    labels = read_unified_labels(pred, len(scan), cm.num_classes)
    return list(cm.classes), [list(c) for c in cm.colors], labels


@app.command("render-frequency", epilog="Example: pcal render-frequency --data kitti_u --store "
                                       "runs/al/labels --store runs/asfda/labels --title AL "
                                       "--title ASFDA --log --out freq.png")
@reports_errors
def render_frequency_cmd(
    data: DATA,
    store: Annotated[list[Path], typer.Option(help="Label store(s), one bar group each. E.g. "
                                              "--store runs/al/labels.")],
    out: Annotated[Path, typer.Option(help="PNG to write. E.g. --out freq.png.")],
    title: Annotated[list[str] | None, typer.Option(help="Titles of the stores. E.g. --title "
                                                    "AL.")] = None,
    log: Annotated[bool, typer.Option(help="Log scale.")] = False,
    size: _SIZE = "1600x700",
) -> None:
    """Plot per class the share of points in the selected voxels vs in the whole split."""
    from pcal.render.frequency import frequency_groups, render_frequency
    from pcal.render.scans import parse_size
    from pcal.select.store import LabelStore

    check_png(out)
    if title and len(title) > len(store):
        raise OptionError("--title", f"{len(title)} titles for {len(store)} --store folders")
    dataset = UnifiedDataset(data)
    m = dataset.manifest
    counts, names = [], list(title or [])
    for i, path in enumerate(store):
        label_store = LabelStore(path)
        label_store.check(dataset)
        # totals are {} while an annotation is unfinished (or was killed): count the records
        totals = label_store.totals or label_store.count(dataset).to_dict()
        counts.append(totals["class_counts"])
        if i >= len(names):
            names.append(str(path))
    split = label_store.split
    groups = frequency_groups(m.point_counts.get(split, {}), counts, m.class_names)
    render_frequency(m.class_names, groups, [f"whole {split} split", *names], out, log=log,
                     size=parse_size(size))
    console.print(f"Wrote {out}")
