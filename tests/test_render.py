"""Renderers: PNGs of the asked size, not blank, deterministic; error-map colours; chart data."""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pcal.datasets import kitti
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.render.frequency import frequency_groups, render_frequency
from pcal.render.scans import (
    CORRECT_RGB,
    WRONG_RGB,
    class_panel,
    error_panel,
    parse_size,
    render,
    selection_panel,
)
from pcal.select import rounds
from pcal.select.options import RoundOptions
from pcal.select.store import LabelStore
from tests.helpers import SAMPLE, assert_one_line_error


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    """The committed kitti64 sample, converted, with one annotated round of 3 voxels."""
    root = tmp_path_factory.mktemp("render")
    convert(SAMPLE.parents[1], root / "u", "semantickitti", TASKS["syn2kitti"])
    dataset = UnifiedDataset(root / "u")
    store = LabelStore(root / "store")
    rounds.select_round(dataset, store, RoundOptions("random", per_round=3), None)
    rounds.annotate_round(dataset, store, rounds.oracle)
    return dataset, store


def pixels(path):
    return np.asarray(Image.open(path).convert("RGB")).reshape(-1, 3).astype(int)


def assert_picture(path, size):
    image = Image.open(path)
    assert image.size == size
    px = pixels(path)
    assert (px.min(axis=1) < 240).mean() > 0.01  # more than 1% of the pixels are not white


def test_class_and_error_panels_render_real_scan(real, tmp_path):
    convert(real / "semantickitti", tmp_path / "u", "semantickitti", TASKS["syn2kitti"])
    dataset = UnifiedDataset(tmp_path / "u")
    scan, m = dataset.load("00/000000"), dataset.manifest
    panel = class_panel(scan.points[:, :3], scan.labels, m.class_names,
                        [c["color"] for c in m.classes], "ground truth")
    render([panel], tmp_path / "gt.png", size=(800, 600))
    assert_picture(tmp_path / "gt.png", (800, 600))
    render([panel], tmp_path / "chase.png", view="chase", size=(640, 360))
    assert_picture(tmp_path / "chase.png", (640, 360))


def test_error_map_colours_match_the_share_of_wrong_points(sample, tmp_path):
    dataset, _ = sample
    scan = dataset.load("00/000000")
    truth = np.where(scan.labels == 0, 13, scan.labels)  # no ignored points: only red / blue
    rng = np.random.default_rng(0)
    pred = truth.copy()
    wrong = rng.random(len(truth)) < 0.3
    pred[wrong] = np.where(truth[wrong] == 1, 2, 1)
    render([error_panel(scan.points[:, :3], truth, pred, "30% wrong")], tmp_path / "e.png",
           size=(1200, 1200), point_size=1, extent=40)
    px = pixels(tmp_path / "e.png")
    red = np.all(px == WRONG_RGB, axis=1).sum()
    blue = np.all(px == CORRECT_RGB, axis=1).sum()
    assert blue > 1000
    assert abs(red / (red + blue) - wrong.mean()) < 0.05  # stated tolerance: 5 points


def test_same_input_gives_the_same_png(sample, tmp_path):
    dataset, store = sample
    scan = dataset.load("00/000000")
    panel = selection_panel(dataset, scan, store.root, boxes=True)
    assert len(panel.boxes) == 3
    for name in ("a.png", "b.png"):
        render([panel], tmp_path / name, size=(500, 400))
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()
    assert_picture(tmp_path / "a.png", (500, 400))


def test_frequency_bars_stand_on_their_class_ticks(sample, tmp_path):
    dataset, store = sample
    m = dataset.manifest
    counts = store.totals["class_counts"]
    groups = frequency_groups(m.point_counts["train"], [counts, counts], m.class_names)
    chart = render_frequency(m.class_names, groups, ["split", "random", "again"],
                             tmp_path / "f.png", size=(900, 400))
    assert_picture(tmp_path / "f.png", (900, 400))
    labelled = np.array([counts[n] for n in m.class_names], dtype=float)
    assert np.allclose(chart.bars[1, :, 2], labelled / labelled.sum())
    split = np.array([m.point_counts["train"][n] for n in m.class_names], dtype=float)
    assert np.allclose(chart.bars[0, :, 2], split / split.sum())
    left, width = chart.bars[..., 0], chart.bars[..., 1]
    # each class's bars: side by side, centred on its tick, clear of the neighbours' slots
    assert np.allclose((left[0] + left[-1] + width[-1]) / 2, chart.ticks)
    assert np.allclose(left[1:], left[:-1] + width[:-1])
    assert (left[0] > chart.ticks - 0.5).all() and (left[-1] + width[-1] < chart.ticks + 0.5).all()
    w, h = chart.canvas
    for x0, y0, x1, y1 in [chart.legend_box, *chart.label_boxes]:  # text inside the canvas
        assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h
    render_frequency(m.class_names, groups, ["split", "random", "again"], tmp_path / "g.png",
                     log=True, size=(900, 400))
    assert_picture(tmp_path / "g.png", (900, 400))


def test_render_cli(sample, tmp_path, run_cli):
    dataset, store = sample
    scan = dataset.load("08/000000")
    kitti.write_labels(tmp_path / "p.label", scan.labels.astype(np.uint32))
    base = ("--data", dataset.root, "--out")
    r = run_cli("render-errors", *base, tmp_path / "e.png", "--scan", "08/000000", "--pred",
                tmp_path / "p.label", "--title", "perfect", "--pred", tmp_path / "p.label",
                "--title", "again", "--size", "800x400")
    assert r.exit_code == 0, r.output
    assert_picture(tmp_path / "e.png", (800, 400))
    for color_by in ("intensity", "height"):
        r = run_cli("render-scan", *base, tmp_path / f"{color_by}.png", "--scan", "00/000000",
                    "--color-by", color_by, "--size", "640x480")
        assert r.exit_code == 0, r.output
        assert_picture(tmp_path / f"{color_by}.png", (640, 480))
    r = run_cli("render-scan", *base, tmp_path / "s.png", "--scan", "00/000000",
                "--color-by", "selection", "--store", store.root, "--boxes")
    assert r.exit_code == 0, r.output
    r = run_cli("render-frequency", *base, tmp_path / "f.png", "--store", store.root, "--log")
    assert r.exit_code == 0, r.output
    assert_picture(tmp_path / "f.png", (1600, 700))


def test_render_cli_errors(sample, tmp_path, run_cli):
    dataset, _ = sample
    base = ("render-errors", "--data", dataset.root, "--out", tmp_path / "x.png")
    kitti.write_labels(tmp_path / "short.label", np.ones(7, np.uint32))
    assert_one_line_error(run_cli(*base, "--scan", "05/000009", "--pred", tmp_path /
                                  "short.label"), "has no scan 05/000009")
    assert_one_line_error(run_cli(*base, "--scan", "00/000000", "--pred", tmp_path /
                                  "short.label"), "short.label", "has 7 labels")
    assert_one_line_error(run_cli(*base, "--scan", "00/000000", "--pred", tmp_path /
                                  "short.label", "--pred", tmp_path / "short.label", "--title",
                                  "one"), "--title", "1 titles for 2 panels")
    assert_one_line_error(run_cli(*base, "--scan", "00/000000", "--checkpoint", tmp_path /
                                  "missing.pt", "--pred", tmp_path / "short.label"),
                          "short.label", "has 7 labels")  # before any model is loaded
    assert_one_line_error(run_cli("render-scan", "--data", dataset.root, "--scan", "00/000000",
                                  "--out", tmp_path / "y.png", "--view", "side"),
                          "--view", "unknown view 'side'")
    assert_one_line_error(run_cli("render-scan", "--data", dataset.root, "--scan", "00/000000",
                                  "--out", tmp_path / "y.png", "--size", "big"), "--size")
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "y.png").exists()
    with pytest.raises(OptionError, match="WIDTHxHEIGHT"):
        parse_size("12")


def test_store_counts_are_json(sample):
    _, store = sample
    assert json.loads(store.index_path.read_text())["totals"]["annotated_voxels"] == 3


def test_default_panel_titles_name_the_run():
    from cli.render import panel_title

    assert panel_title(Path("runs/asfda/best.pt")) == "asfda/best"
    assert panel_title(Path("preds/08/000000.label")) == "08/000000"
    assert panel_title(Path("last.pt")) == "last"


def test_value_panel_spreads_a_colormap_over_the_values():
    from pcal.render.scans import value_panel

    values = np.linspace(0, 1, 101)
    panel = value_panel(np.zeros((101, 3)), values, "intensity")
    assert panel.rgb.shape == (101, 3) and panel.rgb.dtype == np.uint8
    assert not np.array_equal(panel.rgb[0], panel.rgb[-1])
    assert [name for name, _ in panel.legend] == ["0.98", "0.74", "0.50", "0.26", "0.02"]
    assert tuple(panel.rgb[-1]) == panel.legend[0][1]  # the top value has the top colour


@pytest.mark.parametrize("view", ["bev", "chase"])
def test_every_selected_voxel_is_marked_and_the_legend_stays_off_the_points(sample, tmp_path,
                                                                           view):
    from pcal.render.scans import selection_panel

    dataset, store = sample
    scan = dataset.load("00/000000")
    panel = selection_panel(dataset, scan, store.root, boxes=True)
    assert len(panel.markers) == 3
    drawn = render([panel], tmp_path / "s.png", view=view, size=(900, 600))
    image = np.asarray(Image.open(tmp_path / "s.png").convert("RGB")).astype(int)
    (x0, y0, x1, y1), = drawn.images
    markers, inside = drawn.markers[0], drawn.inside[0]
    if view == "bev":
        assert inside.all()  # the sample's voxels lie within 40 m of the sensor
    for (x, y), seen in zip(markers, inside):
        if not seen:
            continue  # (the chase view draws an arrow at the edge instead)
        assert x0 <= x < x1 and y0 <= y < y1
        ring = image[int(y) - 12:int(y) + 13, int(x) - 12:int(x) + 13]
        assert (ring.sum(axis=2) < 60).any() and (ring[..., 2] < 80).any()  # black and gold
    width, height = drawn.canvas
    for tx0, ty0, tx1, ty1 in drawn.texts:  # title and legend inside the canvas
        assert 0 <= tx0 < tx1 <= width and 0 <= ty0 < ty1 <= height
    legend = drawn.texts[-1]
    assert legend[0] >= x1  # beside the points, not over them


def test_render_a_bare_point_file(sample, tmp_path, run_cli):
    dataset, _ = sample
    scan = dataset.load("00/000000")
    bare = tmp_path / "scan.npy"
    np.save(bare, np.asarray(scan.points))
    r = run_cli("render-points", bare, "--out", tmp_path / "h.png", "--size", "640x480")
    assert r.exit_code == 0, r.output
    assert_picture(tmp_path / "h.png", (640, 480))
    kitti.write_labels(tmp_path / "p.label", scan.labels.astype(np.uint32))
    r = run_cli("render-points", bare, "--color-by", "pred", "--pred", tmp_path / "p.label",
                "--task", "syn2kitti", "--out", tmp_path / "p.png", "--size", "640x480")
    assert r.exit_code == 0, r.output
    assert_picture(tmp_path / "p.png", (640, 480))
    assert_one_line_error(run_cli("render-points", bare, "--color-by", "pred", "--pred",
                                  tmp_path / "p.label", "--out", tmp_path / "q.png"),
                          "--task", "needs --task")
    kitti.write_labels(tmp_path / "short.label", np.ones(5, np.uint32))
    assert_one_line_error(run_cli("render-points", bare, "--color-by", "pred", "--pred",
                                  tmp_path / "short.label", "--task", "syn2kitti", "--out",
                                  tmp_path / "q.png"), "short.label", "has 5 labels")
    assert not (tmp_path / "q.png").exists()
