"""Category-frequency plots: each class's share among the selected voxels' points vs the split."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pcal.fileio import atomic_path

SPLIT_RGB = (150, 150, 150)
STORE_RGBS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189)]


#: log plots start at 10**LOG_FLOOR_DECADE (a share of 0 is drawn as no bar).
LOG_FLOOR_DECADE = -6


def log_heights(values: np.ndarray) -> np.ndarray:
    """log10(share) above the floor: the bar height of a log plot (0 for shares below it)."""
    return np.maximum(np.log10(np.maximum(values, 10.0**LOG_FLOOR_DECADE)) - LOG_FLOOR_DECADE, 0)


def shares(counts: dict[str, int], names: list[str]) -> np.ndarray:
    """Per class (in ``names`` order), its share of the counted points (ignored left out)."""
    values = np.array([counts.get(n, 0) for n in names], dtype=np.float64)
    return values / values.sum() if values.sum() else values


def frequency_groups(split_counts: dict[str, int], store_counts: list[dict[str, int]],
                     names: list[str]) -> np.ndarray:
    """(1 + stores, C) shares: the whole split first, then each store's labelled points."""
    return np.stack([shares(split_counts, names), *(shares(c, names) for c in store_counts)])


def render_frequency(names: list[str], groups: np.ndarray, group_titles: list[str],
                     out: str | Path, log: bool = False, size: tuple[int, int] = (1600, 700)):
    """Draw one bar group per class (a bar per row of ``groups``) into the PNG ``out``.

    With ``log``, bars are drawn as log10(share) above a floor of 1e-6 (VTK's chart axes have no
    log scale for bars, which start at 0), with the y ticks labelled as powers of ten. Returns
    the chart's bar plots (their ``y`` are the drawn heights) for inspection.
    """
    from pcal.render.scans import check_png, quiet_pyvista

    out = check_png(out)
    pv = quiet_pyvista()
    chart = pv.Chart2D()
    width = len(groups) + 1
    plots = []
    for g, (heights, title) in enumerate(zip(groups, group_titles)):
        rgb = SPLIT_RGB if g == 0 else STORE_RGBS[(g - 1) % len(STORE_RGBS)]
        y = log_heights(heights) if log else heights
        plots.append(chart.bar(np.arange(len(names)) * width + g, y,
                               color=np.array(rgb) / 255, label=title))
    if log:
        decades = np.arange(LOG_FLOOR_DECADE, 1)
        chart.y_axis.tick_locations = (decades - LOG_FLOOR_DECADE).tolist()
        chart.y_axis.tick_labels = [f"1e{d}" if d else "1" for d in decades]
    chart.x_axis.tick_locations = (np.arange(len(names)) * width
                                   + (len(groups) - 1) / 2).tolist()
    chart.x_axis.tick_labels = names
    chart.x_axis.tick_label_size = 11
    chart.x_axis.label = "class"
    chart.y_axis.label = "share of points" + (" (log)" if log else "")
    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    plotter.add_chart(chart)
    with atomic_path(Path(out)) as tmp:
        plotter.screenshot(str(tmp))
    plotter.close()
    return plots
