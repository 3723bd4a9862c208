"""``pcal predict``: per-point classes (and probabilities) for unlabelled scans."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from pcal.datasets import kitti
from pcal.datasets.pointfile import read_point_file
from pcal.fileio import atomic_path
from pcal.train.predictor import Predictor


def _output_stem(path: Path) -> str:
    name = path.name
    for suffix in (".pcd.bin", ".bin", ".ply", ".pcd", ".npy"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def predict_files(checkpoint_path: str | Path, inputs: list[Path], out: Path,
                  native: bool = False, save_probs: bool = False, device: str = "auto",
                  on_file: Callable[[Path], None] | None = None) -> list[Path]:
    """Predict every scan in ``inputs``; write ``out/<name>.label`` (uint32 unified ids, or with
    ``native`` the training dataset's raw ids) and, with ``save_probs``, ``<name>.probs.npy``
    (N, C) float32. Every input is read and checked before anything is written."""
    predictor = Predictor.load(checkpoint_path, device)
    scans = [(path, read_point_file(path)) for path in inputs]
    written = []
    for path, points in scans:
        logits = predictor.logits(points)
        pred = (logits.argmax(1).cpu().numpy() + 1).astype(np.uint32)
        label_path = out / f"{_output_stem(path)}.label"
        kitti.write_labels(label_path, predictor.task.raw_ids[pred] if native else pred)
        written.append(label_path)
        if save_probs:
            probs_path = out / f"{_output_stem(path)}.probs.npy"
            with atomic_path(probs_path) as tmp, open(tmp, "wb") as f:
                np.save(f, torch.softmax(logits, 1).cpu().numpy().astype(np.float32))
            written.append(probs_path)
        if on_file is not None:
            on_file(path)
    return written
