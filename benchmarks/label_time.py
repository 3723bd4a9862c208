"""Time to label on the labelling page: the real SemanticKITTI scan, a round of 20 voxels
(VCD), labelled in headless Chromium by a scripted annotator who knows the ground truth, with
the page pre-filled by a checkpoint's predictions and without.

Per voxel the annotator labels every point it can, as a person would on this page:

- a voxel of one true class: Enter where the pre-fill is right, else that class's key (all
  points, saved);
- a mixed voxel: where its majority class is not already right, Shift + drag over the whole
  voxel and the majority's key; then for each other class whose points are not already right,
  Esc, Shift + drag a rectangle about its points on screen, Ctrl + drag small rectangles to
  take out the other classes' points that fell in it, and the class's key; then Enter. The
  view (top or side) is the one where the rectangles take in the fewest wrong points.

The seconds are the page's: from the loaded page to the last voxel saved, key presses, drags,
camera flights and redraws included, a person's looking and thinking not. The share of points
labelled right is read from the store afterwards. The annotator places its rectangles with its
own copy of the page's camera (viser's 75 degree field of view, the canvas's aspect); each
selection's count on the page is checked against the count it expected. Several runs, median.
Screenshots of the page go to ``--screenshots``.

    python -m benchmarks.label_time --checkpoint runs/src/best.pt --runs 3
    python -m benchmarks.label_time --checkpoint runs/src/best.pt --strategy random \
        --out benchmarks/results/label_time_random.json
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import signal
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.common import REAL_DATA, cpu_name
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.fileio import atomic_write_text
from pcal.select import rounds
from pcal.select.options import RoundOptions
from pcal.select.store import LabelStore
from pcal.select.strategies import STRATEGIES
from pcal.serve import view
from pcal.serve.page import BOX_SIZE, FLIGHT_SECONDS
from pcal.train.predictor import Predictor, predicted_ids
from tests.browser import (
    VIEWPORT,
    chromium,
    class_keys,
    dismiss_notifications,
    drag_rectangle,
    open_page,
    start_server,
    stop_server,
    wait_for_text,
)

RESULTS = Path(__file__).parent / "results" / "label_time.json"
#: The page's camera: viser's vertical field of view (radians).
FOV = np.radians(75.0)
#: Screen pixels a selection rectangle reaches past the points it is drawn about.
MARGIN = 3
#: The most small rectangles the annotator takes out of one class's selection.
MAX_SUBTRACT = 12


@dataclass
class Voxel:
    """One query of the round: its points (indices into the scan), their truth and pre-fill."""

    points: np.ndarray
    xyz: np.ndarray
    truth: np.ndarray
    prefill: np.ndarray
    center: np.ndarray

    def classes(self) -> list[int]:
        """The voxel's true classes, most points first."""
        classes, counts = np.unique(self.truth, return_counts=True)
        return [int(c) for c in classes[np.argsort(-counts, kind="stable")]]

    def summary(self) -> dict:
        classes = self.classes()
        return {"points": len(self.points), "true_classes": len(classes),
                "majority": classes[0],
                "majority_share": float(np.mean(self.truth == classes[0])),
                "prefill_right": float(np.mean(self.prefill == self.truth))}


def prepare(work: Path, checkpoint: Path, strategy: str, per_round: int
            ) -> tuple[UnifiedDataset, Path, tuple[str, int], list[Voxel]]:
    """The real scan converted, a round of ``per_round`` voxels selected by ``strategy`` with
    the checkpoint, the scan (id, points) and per voxel its truth and the model's pre-fill."""
    convert(REAL_DATA / "semantickitti", work / "u", "semantickitti", TASKS["syn2kitti"],
            side="target")
    dataset = UnifiedDataset(work / "u")
    predictor = Predictor.load(checkpoint, "cpu", dataset.manifest.class_names)
    (scan_id,) = dataset.scan_ids("train")  # the one real scan
    scan = dataset.load(scan_id)
    probabilities = predictor.probabilities(scan)  # the model runs once: selection and pre-fill
    store = LabelStore(work / "labels")
    rounds.select_round(dataset, store, RoundOptions(strategy, per_round=per_round),
                        lambda _: probabilities)
    predicted = predicted_ids(probabilities)
    queries = store.reload().query_points(scan)
    lower, upper = queries.bounds()
    voxels = []
    for q in range(len(queries)):
        points = queries.points(q)
        voxels.append(Voxel(points, scan.points[points, :3].astype(np.float64),
                            scan.labels[points].astype(np.int64), predicted[points],
                            (lower[q] + upper[q]) / 2))
    return dataset, store.root, (scan_id, scan.num_points), voxels


class Annotator:
    """The scripted annotator on one open page: it knows each voxel's truth and places its
    selections with its own copy of the page's camera."""

    def __init__(self, page, dataset: UnifiedDataset, total: int) -> None:
        self.page, self.total = page, total
        self.keys = {**class_keys(dataset), 0: "x"}  # the page's key of each class
        self.names = ["unlabelled", *dataset.manifest.class_names]
        box = page.locator("canvas").first.bounding_box()
        self.canvas = (box["x"], box["y"], box["width"], box["height"])
        self.view = "free"
        self.log = {"keys": 0, "drags": 0, "selections": 0, "selections_as_expected": 0}

    def label(self, number: int, voxel: Voxel, prefilled: bool) -> None:
        """Label voxel ``number`` (1-based) of the round and wait for its save."""
        wait_for_text(self.page, fr"voxel {number} of {self.total} \(open\)")
        shown = voxel.prefill if prefilled else np.full(len(voxel.truth), -1)
        classes = voxel.classes()
        if np.array_equal(shown, voxel.truth):
            self.press("Enter")
        elif len(classes) == 1:
            self.press(self.keys[classes[0]])
        else:
            self.label_mixed(voxel, shown, classes)
            self.press("Enter")
        wait_for_text(self.page, f"{number} of {self.total} voxels saved")

    def label_mixed(self, voxel: Voxel, shown: np.ndarray, classes: list[int]) -> None:
        """Each class whose points are not all shown right, the majority first (over the
        whole voxel), then each other class by its own selection."""
        self.choose_view(voxel, classes[1:])
        camera = self.camera(voxel)
        majority = voxel.truth == classes[0]
        if np.any(shown[majority] != classes[0]):
            self.select(camera, voxel.xyz, np.ones(len(voxel.truth), bool))
            self.press(self.keys[classes[0]])
            shown = np.full(len(shown), classes[0])
        for c in classes[1:]:
            wanted = voxel.truth == c
            if np.all(shown[wanted] == c):
                continue
            self.press("Escape")
            wait_for_text(self.page, r"Selected: 0 points")
            self.select(camera, voxel.xyz, wanted)
            self.press(self.keys[c])

    def choose_view(self, voxel: Voxel, minorities: list[int]) -> None:
        """Top or side, whichever view's rectangles about the minority classes take in the
        fewest points of other classes; the camera's flight is waited for."""
        def intruders(kind: str) -> int:
            camera = self.camera(voxel, kind)
            pixels = self.pixels(camera, voxel.xyz)
            return sum(int(np.sum(self.in_box(pixels, *self.about(pixels[voxel.truth == c]))
                                  & (voxel.truth != c))) for c in minorities)

        best = min(("top", "side"), key=intruders)
        if best != self.view:
            self.press({"top": "t", "side": "s"}[best])
            self.view = best
        wait_for_text(self.page, f"View: {best}")
        time.sleep(FLIGHT_SECONDS + 0.3)  # the flight, and the browser reporting its camera

    def camera(self, voxel: Voxel, kind: str | None = None) -> view.Camera:
        position, look_at = view.view_pose(voxel.center, kind or self.view, BOX_SIZE)
        return view.Camera.looking_at(position, look_at, FOV,
                                      self.canvas[2] / self.canvas[3])

    def pixels(self, camera: view.Camera, xyz: np.ndarray) -> np.ndarray:
        """(N, 2) page pixels of world points."""
        x, y, width, height = self.canvas
        screen, _ = camera.screen(xyz)
        return screen * [width, height] + [x, y]

    @staticmethod
    def in_box(pixels: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        """(N,) bool: pixels inside the rectangle from ``low`` to ``high``."""
        return np.all((pixels >= low) & (pixels <= high), axis=1)

    @staticmethod
    def about(pixels: np.ndarray, margin: float = MARGIN) -> tuple[np.ndarray, np.ndarray]:
        """The rectangle (whole pixels) about ``pixels``, ``margin`` past them."""
        return (np.floor(pixels.min(axis=0) - margin),
                np.ceil(pixels.max(axis=0) + margin))

    def select(self, camera: view.Camera, xyz: np.ndarray, wanted: np.ndarray) -> None:
        """Shift + drag about the wanted points, then Ctrl + drag small rectangles about the
        others that fell in (each kept clear of the wanted points); the page's count of the
        selection is checked against the one expected."""
        pixels = self.pixels(camera, xyz)
        rectangle = self.about(pixels[wanted])
        selected = self.in_box(pixels, *rectangle)
        self.drag(*rectangle, "Shift")
        for i in np.flatnonzero(selected & ~wanted)[:MAX_SUBTRACT]:
            if not selected[i]:
                continue  # taken out with an earlier one
            reach = np.abs(pixels[wanted] - pixels[i]).max(axis=1).min() - 1
            if reach < 3:
                continue  # too close to a wanted point to take out alone
            cut = self.about(pixels[i:i + 1], min(reach, 8.0) - 1)
            self.drag(*cut, "Control")
            selected &= ~self.in_box(pixels, *cut)
        self.log["selections"] += 1
        shown = wait_for_text(self.page, r"Selected: \d+ points")
        self.log["selections_as_expected"] += int(
            re.search(r"\d+", shown).group() == str(int(selected.sum())))

    def drag(self, low: np.ndarray, high: np.ndarray, modifier: str) -> None:
        drag_rectangle(self.page, tuple(int(v) for v in low), tuple(int(v) for v in high),
                       modifier)
        self.log["drags"] += 1
        time.sleep(0.2)  # the page's answer to the drag

    def press(self, key: str) -> None:
        self.page.keyboard.press(key)
        self.log["keys"] += 1


def label_once(browser, dataset: UnifiedDataset, store: Path, scan: tuple[str, int],
               voxels: list[Voxel], checkpoint: Path | None, screenshots: Path | None) -> dict:
    """Label the round once on a fresh copy of the store; returns the annotator's actions,
    the seconds and the share of points labelled right (read from the store)."""
    copy = Path(tempfile.mkdtemp()) / "labels"
    shutil.copytree(store, copy)
    extra = ["--checkpoint", str(checkpoint), "--device", "cpu"] if checkpoint else []
    server, address = start_server(dataset.root, copy, *extra)
    page = None
    try:
        page = open_page(browser, address)
        wait_for_text(page, fr"voxel 1 of {len(voxels)} \(open\)")
        if screenshots is not None:
            take_screenshots(page, screenshots, len(voxels))
        annotator = Annotator(page, dataset, len(voxels))
        start = time.perf_counter()
        for number, voxel in enumerate(voxels, start=1):
            annotator.label(number, voxel, checkpoint is not None)
        seconds = time.perf_counter() - start
    finally:
        if page is not None:
            page.close()  # an open page keeps drawing (in software here), taking a core
        stop_server(server, signal.SIGTERM)
    labels = LabelStore(copy).load_scan(*scan)
    right = [labels.labels[v.points] == v.truth for v in voxels]
    shutil.rmtree(copy.parent)
    points = sum(len(r) for r in right)
    return {**annotator.log, "seconds": seconds, "seconds_per_voxel": seconds / len(voxels),
            "points_right": sum(int(r.sum()) for r in right) / points,
            "mixed_points_right": _share(right, voxels, mixed=True)}


def _share(right: list[np.ndarray], voxels: list[Voxel], mixed: bool) -> float | None:
    """The share of points labelled right in the (mixed or pure) voxels, None where none."""
    picked = [r for r, v in zip(right, voxels) if (len(v.classes()) > 1) == mixed]
    total = sum(len(r) for r in picked)
    return sum(int(r.sum()) for r in picked) / total if total else None


def take_screenshots(page, folder: Path, total: int) -> None:
    """``annotate_page.png`` (the first voxel, pre-filled, the scan in the model's classes) and
    ``annotate_selection.png`` (coloured by intensity, the left half of the voxel selected);
    the page is left as it was."""
    dismiss_notifications(page)
    time.sleep(2.5)  # the camera's flight
    page.screenshot(path=str(folder / "annotate_page.png"))
    page.keyboard.press("c")
    drag_rectangle(page, (5, 5), (VIEWPORT["width"] // 2, VIEWPORT["height"] - 5))
    wait_for_text(page, "Selected: [1-9]")
    time.sleep(1)
    page.screenshot(path=str(folder / "annotate_selection.png"))
    page.keyboard.press("Escape")
    page.keyboard.press("c")
    wait_for_text(page, "Selected: 0")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--voxels", type=int, default=20, help="the round's voxels")
    parser.add_argument("--strategy", choices=STRATEGIES, default="vcd",
                        help="which voxels are queried (VCD picks those the model is least "
                             "sure of, where its pre-fill is least often right)")
    parser.add_argument("--screenshots", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp())
    dataset, store, scan, voxels = prepare(work, args.checkpoint, args.strategy,
                                              args.voxels)
    runs = {"prefilled": [], "no_prefill": []}
    with chromium() as browser:
        for run in range(args.runs):
            for name, checkpoint in (("prefilled", args.checkpoint), ("no_prefill", None)):
                shots = args.screenshots if run == 0 and checkpoint else None
                runs[name].append(label_once(browser, dataset, store, scan, voxels,
                                             checkpoint, shots))
                print(name, run, runs[name][-1], flush=True)
    summary = {name: {"median_seconds": statistics.median(r["seconds"] for r in rs),
                      "median_seconds_per_voxel": statistics.median(
                          r["seconds_per_voxel"] for r in rs),
                      "runs": rs} for name, rs in runs.items()}
    result = {"checkpoint": str(args.checkpoint), "strategy": args.strategy,
              "viewport": VIEWPORT, "runs": args.runs, "made": cpu_name(),
              "voxels": [v.summary() for v in voxels],
              "mixed_voxels": sum(len(v.classes()) > 1 for v in voxels), **summary,
              "ratio_prefilled_to_no_prefill": summary["prefilled"]["median_seconds"] /
              summary["no_prefill"]["median_seconds"]}
    atomic_write_text(args.out, json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "voxels"}, indent=2))
    shutil.rmtree(work)


if __name__ == "__main__":
    main()
