"""Time to label on the labelling page: the real SemanticKITTI scan, a round of 5 voxels (VCD),
the page pre-filled by a checkpoint's predictions, labelled in headless Chromium by a scripted
annotator who knows the ground truth.

Per voxel the annotator presses Enter where the pre-filled labels are all right, else the key
of the voxel's most common true class (one key: all points, saved). The seconds are the
page's: from the loaded page to the last voxel saved, key presses and redraws included, a
person's looking and thinking not. The baseline, in the same run, is the page without
pre-fill (one class key per voxel). Several runs, median. Screenshots of the page go to
``--screenshots``.

    python -m benchmarks.label_time --checkpoint runs/src/best.pt --runs 3
    python -m benchmarks.label_time --checkpoint runs/src/best.pt --strategy random \
        --out benchmarks/results/label_time_random.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import REAL_DATA
from pcal.datasets.classmaps import TASKS
from pcal.datasets.convert import convert
from pcal.datasets.unified import UnifiedDataset
from pcal.fileio import atomic_write_text
from pcal.select import rounds
from pcal.select.options import RoundOptions
from pcal.select.store import LabelStore
from pcal.select.strategies import STRATEGIES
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


def prepare(work: Path, checkpoint: Path, strategy: str = "vcd"
            ) -> tuple[UnifiedDataset, Path, list[dict]]:
    """The real scan converted, a round of 5 voxels selected by ``strategy`` with the
    checkpoint, and per voxel its truth and the model's pre-fill."""
    convert(REAL_DATA / "semantickitti", work / "u", "semantickitti", TASKS["syn2kitti"],
            side="target")
    dataset = UnifiedDataset(work / "u")
    predictor = Predictor.load(checkpoint, "cpu", dataset.manifest.class_names)
    (scan_id,) = dataset.scan_ids("train")  # the one real scan
    scan = dataset.load(scan_id)
    probabilities = predictor.probabilities(scan)  # the model runs once: selection and pre-fill
    store = LabelStore(work / "labels")
    rounds.select_round(dataset, store, RoundOptions(strategy, per_round=5),
                        lambda _: probabilities)
    predicted = predicted_ids(probabilities)
    queries = store.reload().query_points(scan)
    voxels = []
    for q in range(len(queries)):
        points = queries.points(q)
        truth = scan.labels[points]
        classes, counts = np.unique(truth, return_counts=True)
        voxels.append({"points": len(points), "true_classes": len(classes),
                       "majority": int(classes[counts.argmax()]),
                       "majority_share": float(counts.max() / len(points)),
                       "prefill_right": float((predicted[points] == truth).mean()),
                       "truth": truth, "prefill": predicted[points]})
    return dataset, store.root, voxels


def label_once(browser, data: Path, store: Path, voxels: list[dict], checkpoint: Path | None,
               screenshots: Path | None) -> dict:
    """Label the round once on a fresh copy of the store; returns keys, seconds, accuracy."""
    copy = Path(tempfile.mkdtemp()) / "labels"
    shutil.copytree(store, copy)
    extra = ["--checkpoint", str(checkpoint), "--device", "cpu"] if checkpoint else []
    server, address = start_server(data, copy, *extra)
    page = None
    try:
        page = open_page(browser, address)
        wait_for_text(page, r"voxel 1 of 5 \(open\)")
        if screenshots is not None:
            take_screenshots(page, screenshots)
        class_key = {**class_keys(UnifiedDataset(data)), 0: "x"}  # the page's keys
        keys, start = [], time.perf_counter()
        for number, voxel in enumerate(voxels, start=1):
            wait_for_text(page, fr"voxel {number} of 5 \(open\)")
            right = checkpoint is not None and voxel["prefill_right"] == 1.0
            key = "Enter" if right else class_key[voxel["majority"]]
            page.keyboard.press(key)
            keys.append(key)
            wait_for_text(page, f"{number} of 5 voxels saved")
        seconds = time.perf_counter() - start
    finally:
        if page is not None:
            page.close()  # an open page keeps drawing (in software here), taking a core
        stop_server(server, signal.SIGTERM)
    saved = [v["truth"] if k == "Enter" else np.full(v["points"], v["majority"])
             for k, v in zip(keys, voxels)]
    right = sum(int((s == v["truth"]).sum()) for s, v in zip(saved, voxels))
    shutil.rmtree(copy.parent)
    return {"keys": keys, "seconds": seconds,
            "points_right": right / sum(v["points"] for v in voxels)}


def take_screenshots(page, folder: Path) -> None:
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
    parser.add_argument("--strategy", choices=STRATEGIES, default="vcd",
                        help="which voxels are queried (VCD picks those the model is least "
                             "sure of, where its pre-fill is least often right)")
    parser.add_argument("--screenshots", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp())
    dataset, store, voxels = prepare(work, args.checkpoint, args.strategy)
    runs = {"prefilled": [], "no_prefill": []}
    with chromium() as browser:
        for run in range(args.runs):
            for name, checkpoint in (("prefilled", args.checkpoint), ("no_prefill", None)):
                shots = args.screenshots if run == 0 and checkpoint else None
                runs[name].append(label_once(browser, dataset.root, store, voxels, checkpoint,
                                             shots))
                print(name, run, runs[name][-1])
    summary = {name: {"median_seconds": statistics.median(r["seconds"] for r in rs),
                      "seconds": [r["seconds"] for r in rs], "keys": rs[0]["keys"],
                      "key_presses": len(rs[0]["keys"]),
                      "points_right": rs[0]["points_right"]} for name, rs in runs.items()}
    result = {"checkpoint": str(args.checkpoint), "strategy": args.strategy,
              "viewport": VIEWPORT, "runs": args.runs,
              "voxels": [{k: v for k, v in voxel.items() if k not in ("truth", "prefill")}
                         for voxel in voxels], **summary,
              "ratio_prefilled_to_no_prefill": summary["prefilled"]["median_seconds"] /
              summary["no_prefill"]["median_seconds"]}
    atomic_write_text(args.out, json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    shutil.rmtree(work)


if __name__ == "__main__":
    main()
