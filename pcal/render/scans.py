"""Scans drawn off screen with pyvista: coloured points, panels side by side, a legend."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pcal.datasets.classmaps import IGNORED_RGB
from pcal.errors import OptionError
from pcal.fileio import atomic_path

VIEWS = ("bev", "chase")
CORRECT_RGB = (40, 90, 255)
WRONG_RGB = (255, 30, 30)
BACKGROUND_RGB = (200, 200, 200)


@dataclass
class Panel:
    """One view's content: points (N, 3), their colours (N, 3) uint8, a title, legend entries
    (name, rgb) and boxes ((lo, hi) corners) to draw as wireframes."""

    xyz: np.ndarray
    rgb: np.ndarray
    title: str = ""
    legend: list[tuple[str, tuple[int, int, int]]] = field(default_factory=list)
    boxes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)


def palette(colors: list[list[int]]) -> np.ndarray:
    """(C + 1, 3) uint8: row 0 the ignored grey, row k the colour of class k."""
    return np.array([IGNORED_RGB, *colors], dtype=np.uint8)


def class_panel(xyz: np.ndarray, labels: np.ndarray, names: list[str], colors: list[list[int]],
                title: str) -> Panel:
    """Points coloured by class (ground truth or prediction); the legend lists present classes."""
    table = palette(colors)
    present = sorted(set(np.unique(labels).tolist()) - {0})
    legend = [(names[k - 1], tuple(int(c) for c in table[k])) for k in present]
    return Panel(xyz, table[labels], title, legend)


def value_panel(xyz: np.ndarray, values: np.ndarray, title: str, unit: str = "",
                colormap: str = "viridis") -> Panel:
    """Points coloured by a number each (intensity, height) on ``colormap`` between the 2nd
    and 98th percentile (so that a few outliers do not flatten it); the legend gives the
    colours of five values."""
    from matplotlib import colormaps

    values = np.asarray(values, dtype=np.float64)
    lo, hi = (np.percentile(values, [2, 98]) if len(values) else (0.0, 1.0))
    hi = hi if hi > lo else lo + 1e-6
    ramp = colormaps[colormap]
    rgb = (ramp(np.clip((values - lo) / (hi - lo), 0, 1))[:, :3] * 255).astype(np.uint8)
    legend = [(f"{v:.2f}{unit}", tuple(int(c * 255) for c in ramp(t)[:3]))
              for t, v in zip(np.linspace(1, 0, 5), np.linspace(hi, lo, 5))]
    return Panel(xyz, rgb, title, legend)


def error_panel(xyz: np.ndarray, truth: np.ndarray, pred: np.ndarray, title: str) -> Panel:
    """Correct points blue, wrong ones red, ignored (ground truth 0) grey."""
    rgb = np.where((pred == truth)[:, None], CORRECT_RGB, WRONG_RGB).astype(np.uint8)
    rgb[truth == 0] = IGNORED_RGB
    wrong = float(np.mean(pred[truth > 0] != truth[truth > 0])) if (truth > 0).any() else 0.0
    return Panel(xyz, rgb, f"{title} ({100 * wrong:.1f}% wrong)",
                 [("correct", CORRECT_RGB), ("wrong", WRONG_RGB), ("ignored", IGNORED_RGB)])


def quiet_pyvista():
    """pyvista, with VTK's warning about a missing X display silenced: without a display VTK
    renders off screen by itself (EGL / OSMesa), so the warning is only noise."""
    import pyvista as pv  # heavy: loaded on first use
    from vtkmodules.vtkCommonCore import vtkLogger

    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    return pv


def check_png(path: str | Path) -> Path:
    """``path`` if it names a ``.png`` file (what every picture is written as); else raises
    :class:`OptionError`."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise OptionError("--out", f"{path} must be a .png file")
    return path


def parse_size(text: str) -> tuple[int, int]:
    """'1600x900' -> (1600, 900)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise OptionError("--size", f"{text!r} is not WIDTHxHEIGHT, e.g. 1600x900") from None
    if not (16 <= width <= 8192 and 16 <= height <= 8192):
        raise OptionError("--size", f"{text!r}: width and height must be 16 to 8192")
    return width, height


def _camera(plotter, view: str, extent: float) -> None:
    if view == "bev":
        plotter.camera_position = [(0, 0, 3 * extent), (0, 0, 0), (1, 0, 0)]  # ahead is up
        plotter.enable_parallel_projection()
        plotter.camera.parallel_scale = extent
    else:  # chase: behind and above the sensor, looking ahead
        plotter.camera_position = [(-0.45 * extent, 0, 0.25 * extent), (0.3 * extent, 0, 0),
                                   (0, 0, 1)]


def render(panels: list[Panel], out: str | Path, view: str = "bev",
           size: tuple[int, int] = (1600, 900), point_size: float = 2.0,
           extent: float = 40.0) -> Path:
    """Draw ``panels`` side by side into the PNG ``out`` (written atomically).

    ``view`` is "bev" (bird's eye, parallel projection over ``extent`` metres) or "chase"
    (perspective from behind the sensor). The same input gives the same PNG on one machine.
    """
    if view not in VIEWS:
        raise OptionError("--view", f"unknown view {view!r} (choose bev or chase)")
    out = check_png(out)
    for option, value in (("--point-size", point_size), ("--extent", extent)):
        if not 0 < value < float("inf"):
            raise OptionError(option, f"must be a positive number, got {value}")
    pv = quiet_pyvista()
    plotter = pv.Plotter(off_screen=True, window_size=list(size), shape=(1, len(panels)),
                         border=False)
    plotter.disable_anti_aliasing(all_renderers=True)  # exact class colours, no blending
    for i, panel in enumerate(panels):
        plotter.subplot(0, i)
        plotter.set_background("white")
        cloud = pv.PolyData(np.asarray(panel.xyz, dtype=np.float32))
        cloud["rgb"] = np.asarray(panel.rgb, dtype=np.uint8)
        plotter.add_mesh(cloud, scalars="rgb", rgb=True, point_size=point_size,
                         style="points", render_points_as_spheres=False, lighting=False)
        for lo, hi in panel.boxes:
            plotter.add_mesh(pv.Box(bounds=(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])),
                             style="wireframe", color="black", line_width=2)
        if panel.title:
            plotter.add_text(panel.title, font_size=12, color="black")
        if panel.legend:
            plotter.add_legend([[name, np.array(rgb) / 255] for name, rgb in panel.legend],
                               bcolor="white", face="rectangle", loc="upper right",
                               size=(0.3, min(0.9, 0.035 * len(panel.legend))))
        _camera(plotter, view, extent)
    with atomic_path(out) as tmp:
        plotter.screenshot(str(tmp))
    plotter.close()
    return out


def selection_panel(dataset, scan, store_root: Path, boxes: bool = False) -> Panel:
    """The points of the scan's selected voxels in their class colours, the rest light grey;
    optionally the selected voxels' boxes, taken from Open3D's ``VoxelGrid``."""
    from pcal.select.store import LabelStore
    from pcal.voxel import open3d_voxel_grid

    store = LabelStore(store_root)
    store.check(dataset)
    queries = store.query_points(scan)
    xyz = np.asarray(scan.points[:, :3])
    selected = queries.mask
    m = dataset.manifest
    table = palette([c["color"] for c in m.classes])
    rgb = np.tile(np.array(BACKGROUND_RGB, dtype=np.uint8), (len(xyz), 1))
    rgb[selected] = table[scan.labels[selected]]
    present = sorted(set(np.unique(scan.labels[selected]).tolist()) - {0})
    legend = [(m.class_names[k - 1], tuple(int(c) for c in table[k])) for k in present]
    panel = Panel(xyz, rgb, f"{scan.scan_id}: {len(queries)} selected voxels, "
                            f"{int(selected.sum())} points", legend)
    if boxes and selected.any() and store.rounding == "floor":
        grid = open3d_voxel_grid(xyz[selected], store.voxel_size)
        origin, size = np.asarray(grid.origin), store.voxel_size
        for voxel in grid.get_voxels():
            lo = origin + np.asarray(voxel.grid_index) * size
            panel.boxes.append((lo, lo + size))
    elif boxes and selected.any():  # Open3D's grid floors: truncated cells are drawn as such
        panel.boxes.extend(zip(*queries.bounds()))
    return panel
