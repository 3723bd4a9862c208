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
    markers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


@dataclass
class Drawn:
    """Where things landed in a rendered picture, in pixels from its top left: each panel's
    image box and markers (x, y, inside the image), and the text boxes (x0, y0, x1, y1)."""

    canvas: tuple[int, int]
    images: list[tuple[int, int, int, int]]
    markers: list[np.ndarray]
    inside: list[np.ndarray]
    texts: list[tuple[float, float, float, float]]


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


#: Pixels above each panel for its title, and the share of a panel's width for its legend.
TITLE_PX, LEGEND_SHARE = 34, 0.24
#: On-screen size of a selected voxel's marker ring (points^2, matplotlib's scatter size).
MARKER_SIZE = 260


def render(panels: list[Panel], out: str | Path, view: str = "bev",
           size: tuple[int, int] = (1600, 900), point_size: float = 2.0,
           extent: float = 40.0) -> Drawn:
    """Draw ``panels`` side by side into the PNG ``out`` (written atomically): each panel's
    points (pyvista, off screen, pixel for pixel), its title above, its legend in a column
    beside the points (never over them, its font shrunk until it fits), and a ring around
    each marker (selected voxels), an arrow at the edge for one out of view.

    ``view`` is "bev" (bird's eye, parallel projection over ``extent`` metres) or "chase"
    (perspective from behind the sensor). The same input gives the same PNG on one machine.
    """
    if view not in VIEWS:
        raise OptionError("--view", f"unknown view {view!r} (choose bev or chase)")
    out = check_png(out)
    for option, value in (("--point-size", point_size), ("--extent", extent)):
        if not 0 < value < float("inf"):
            raise OptionError(option, f"must be a positive number, got {value}")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    width, height = size
    slot = width // len(panels)
    legend_px = int(slot * LEGEND_SHARE) if any(p.legend for p in panels) else 0
    image_w, image_h = slot - legend_px, height - TITLE_PX
    fig = Figure(figsize=(width / 100, height / 100), dpi=100, facecolor="white")
    FigureCanvasAgg(fig)
    drawn = Drawn(size, [], [], [], [])
    for i, panel in enumerate(panels):
        image, pixels = _points_image(panel, view, (image_w, image_h), point_size, extent)
        x0 = i * slot
        fig.figimage(image, xo=x0, yo=0, origin="upper", zorder=-1)  # under the rings
        inside = ((pixels[:, 0] >= 0) & (pixels[:, 0] < image_w) & (pixels[:, 1] >= 0)
                  & (pixels[:, 1] < image_h)) if len(pixels) else np.zeros(0, bool)
        drawn.images.append((x0, TITLE_PX, x0 + image_w, height))
        drawn.markers.append(pixels + np.array([x0, TITLE_PX]))
        drawn.inside.append(inside)
        overlay = fig.add_axes((x0 / width, 0, image_w / width, image_h / height))
        overlay.set_xlim(0, image_w)
        overlay.set_ylim(image_h, 0)
        overlay.axis("off")
        _draw_markers(overlay, pixels, inside, (image_w, image_h))
        title = _fitted_text(fig, panel.title, x0 + 6, TITLE_PX / 2, slot - 12, 13)
        drawn.texts.append(title)
        if panel.legend:
            drawn.texts.append(_legend(fig, panel.legend, x0 + image_w, slot - image_w))
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=100)
    return drawn


def _points_image(panel: Panel, view: str, size: tuple[int, int], point_size: float,
                  extent: float) -> tuple[np.ndarray, np.ndarray]:
    """The panel's points rendered by pyvista (H, W, 3), and its markers' pixel positions
    (x from the left, y from the top)."""
    pv = quiet_pyvista()
    plotter = pv.Plotter(off_screen=True, window_size=list(size), border=False)
    plotter.disable_anti_aliasing()  # exact class colours, no blending
    plotter.set_background("white")
    cloud = pv.PolyData(np.asarray(panel.xyz, dtype=np.float32))
    cloud["rgb"] = np.asarray(panel.rgb, dtype=np.uint8)
    plotter.add_mesh(cloud, scalars="rgb", rgb=True, point_size=point_size, style="points",
                     render_points_as_spheres=False, lighting=False)
    for lo, hi in panel.boxes:
        plotter.add_mesh(pv.Box(bounds=(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])),
                         style="wireframe", color="black", line_width=2)
    _camera(plotter, view, extent)
    image = plotter.screenshot(return_img=True)
    renderer = plotter.renderer
    pixels = []
    for point in np.asarray(panel.markers, dtype=np.float64).reshape(-1, 3):
        renderer.SetWorldPoint(*point, 1.0)
        renderer.WorldToDisplay()
        x, y, depth = renderer.GetDisplayPoint()
        behind = not 0 <= depth <= 1  # behind a perspective camera: off the picture
        pixels.append((-1e6, -1e6) if behind else (x, size[1] - y))
    plotter.close()
    return image[:, :, :3], np.array(pixels, dtype=np.float64).reshape(-1, 2)


def _draw_markers(ax, pixels: np.ndarray, inside: np.ndarray, size: tuple[int, int]) -> None:
    """A black-and-yellow ring around each marker in view; a red arrow at the nearest edge,
    pointing out, for each one out of view."""
    if inside.any():
        ax.scatter(*pixels[inside].T, s=MARKER_SIZE, facecolors="none", edgecolors="black",
                   linewidths=3.5)
        ax.scatter(*pixels[inside].T, s=MARKER_SIZE, facecolors="none", edgecolors="gold",
                   linewidths=1.5)
    centre = np.array(size, dtype=np.float64) / 2
    for x, y in pixels[~inside]:
        direction = np.array([x, y]) - centre if x > -1e5 else np.array([0.0, 1.0])
        direction /= np.abs(direction / (centre - 14)).max() or 1.0
        tip = centre + direction
        ax.annotate("", xy=tip, xytext=tip - 0.08 * direction,
                    arrowprops=dict(arrowstyle="-|>", color="red", lw=2.5))


def _fitted_text(fig, text: str, x: float, y: float, max_width: float, font: float) -> tuple:
    """``text`` left-aligned at pixel (x, y from the top), its font shrunk until it is at
    most ``max_width`` wide; returns its box (x0, y0, x1, y1) from the top left."""
    width, height = fig.get_size_inches() * fig.dpi
    label = fig.text(x / width, 1 - y / height, text, fontsize=font, va="center", ha="left")
    renderer = fig.canvas.get_renderer()
    while font > 6 and label.get_window_extent(renderer).width > max_width:
        font -= 0.5
        label.set_fontsize(font)
    return _from_top(label.get_window_extent(renderer), height)


def _legend(fig, entries: list[tuple[str, tuple[int, int, int]]], x: float,
            column: float) -> tuple:
    """The legend in the column of ``column`` pixels from pixel ``x``, black text beside
    colour squares, its font shrunk until it fits; returns its box from the top left."""
    from matplotlib.patches import Patch

    width, height = fig.get_size_inches() * fig.dpi
    handles = [Patch(facecolor=np.array(rgb) / 255, edgecolor="black", linewidth=0.5,
                     label=name) for name, rgb in entries]
    font = 11.0
    renderer = fig.canvas.get_renderer()
    while True:
        legend = fig.legend(handles=handles, loc="upper left", frameon=False, fontsize=font,
                            bbox_to_anchor=((x + 4) / width, 1 - TITLE_PX / height),
                            handlelength=1.2, borderaxespad=0)
        box = legend.get_window_extent(renderer)
        if font <= 5 or (box.width <= column - 6 and box.height <= height - TITLE_PX):
            return _from_top(box, height)
        legend.remove()
        font -= 0.5


def _from_top(box, height: float) -> tuple[float, float, float, float]:
    return (box.x0, height - box.y1, box.x1, height - box.y0)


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
                            f"{int(selected.sum())} points (ringed)", legend)
    if len(queries):
        lows, highs = queries.bounds()
        panel.markers = (np.asarray(lows) + np.asarray(highs)) / 2
    if boxes and selected.any() and store.rounding == "floor":
        grid = open3d_voxel_grid(xyz[selected], store.voxel_size)
        origin, size = np.asarray(grid.origin), store.voxel_size
        for voxel in grid.get_voxels():
            lo = origin + np.asarray(voxel.grid_index) * size
            panel.boxes.append((lo, lo + size))
    elif boxes and selected.any():  # Open3D's grid floors: truncated cells are drawn as such
        panel.boxes.extend(zip(*queries.bounds()))
    return panel
