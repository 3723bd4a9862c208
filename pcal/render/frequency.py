"""Category-frequency plots: each class's share among the selected voxels' points vs the split."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pcal.fileio import atomic_path

SPLIT_RGB = (150, 150, 150)
STORE_RGBS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189)]
#: The share of a class's slot that its bars fill (the rest separates neighbouring classes).
GROUP_WIDTH = 0.8


def shares(counts: dict[str, int], names: list[str]) -> np.ndarray:
    """Per class (in ``names`` order), its share of the counted points (ignored left out)."""
    values = np.array([counts.get(n, 0) for n in names], dtype=np.float64)
    return values / values.sum() if values.sum() else values


def frequency_groups(split_counts: dict[str, int], store_counts: list[dict[str, int]],
                     names: list[str]) -> np.ndarray:
    """(1 + stores, C) shares: the whole split first, then each store's labelled points."""
    return np.stack([shares(split_counts, names), *(shares(c, names) for c in store_counts)])


@dataclass
class FrequencyChart:
    """What was drawn, in data and pixel units, for checking: each class's tick ``ticks``
    (C,), each group's bars as (left, width, height) rows (groups, C, 3), and the pixel boxes
    (x0, y0, x1, y1) of the legend, the tick labels and the canvas."""

    ticks: np.ndarray
    bars: np.ndarray
    legend_box: tuple[float, float, float, float]
    label_boxes: list[tuple[float, float, float, float]]
    canvas: tuple[int, int]


def render_frequency(names: list[str], groups: np.ndarray, group_titles: list[str],
                     out: str | Path, log: bool = False,
                     size: tuple[int, int] = (1600, 700)) -> FrequencyChart:
    """Draw one bar group per class, a bar per row of ``groups``, centred on the class's tick,
    into the PNG ``out`` (matplotlib; written atomically). With ``log`` the share axis is
    logarithmic and a share of 0 draws no bar. The legend stands above the bars."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from pcal.render.scans import check_png

    out = check_png(out)
    ticks = np.arange(len(names), dtype=np.float64)
    width = GROUP_WIDTH / len(groups)
    fig = Figure(figsize=(size[0] / 100, size[1] / 100), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)  # no pyplot: no global figure state, no backend switch
    ax = fig.subplots()
    bars = []
    for g, (heights, title) in enumerate(zip(groups, group_titles)):
        rgb = SPLIT_RGB if g == 0 else STORE_RGBS[(g - 1) % len(STORE_RGBS)]
        left = ticks - GROUP_WIDTH / 2 + g * width
        drawn = np.where(heights > 0, heights, np.nan) if log else heights
        ax.bar(left, drawn, width=width, align="edge", color=np.array(rgb) / 255, label=title)
        bars.append(np.column_stack([left, np.full(len(names), width), heights]))
    if log:
        ax.set_yscale("log")
    ax.set_xticks(ticks, names, rotation=45, ha="right", rotation_mode="anchor")
    ax.set_xlim(-0.6, len(names) - 0.4)
    ax.set_ylabel("share of points" + (" (log scale)" if log else ""))
    ax.grid(axis="y", alpha=0.3)
    legend = ax.legend(loc="lower left", bbox_to_anchor=(0, 1.01), ncols=len(groups),
                       frameon=False)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    chart = FrequencyChart(ticks, np.stack(bars), tuple(legend.get_window_extent(renderer).extents),
                           [tuple(t.get_window_extent(renderer).extents)
                            for t in ax.get_xticklabels()], size)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=100)
    return chart
