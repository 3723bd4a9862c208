"""``pcal predict``: per-point classes (and probabilities) for unlabelled scans.

Inputs are files or folders (searched recursively). Each scan's outputs are named by its key:
``SS/NNNNNN`` for a file in a KITTI layout (``.../sequences/SS/velodyne/NNNNNN.bin``, a
converted dataset's scan id, so that ``pcal select --probs OUT`` reads the probabilities), else
its path relative to the folder it was found in (a file given by name: its name), without the
suffix. Two inputs with one key are refused before anything is written; scans are read and
predicted one at a time, so a sequence of thousands runs in the memory of one.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch

from pcal.datasets import kitti
from pcal.datasets.pointfile import SUFFIXES, read_point_file
from pcal.errors import BadFileError, OptionError
from pcal.fileio import atomic_path
from pcal.train.predictor import Predictor, predicted_ids

#: What ``pcal predict`` writes beside ``KEY.label`` with ``--save-probs``.
PROBS_SUFFIX = ".probs.npy"


def _without_suffix(name: str) -> str:
    for suffix in (".pcd.bin", *SUFFIXES):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return Path(name).stem


def scan_key(path: Path, folder: Path | None = None) -> str:
    """Where the outputs of the scan ``path`` go (relative, no suffix); ``folder``: the input
    folder it was found in.

    >>> scan_key(Path("kitti/sequences/08/velodyne/000123.bin"))
    '08/000123'
    >>> scan_key(Path("drive/a/scan.ply"), Path("drive"))
    'a/scan'
    """
    parts = path.parts
    if len(parts) >= 4 and parts[-2] == "velodyne" and parts[-4] == "sequences":
        return f"{parts[-3]}/{_without_suffix(parts[-1])}"
    relative = path.relative_to(folder) if folder is not None else Path(path.name)
    return (relative.parent / _without_suffix(relative.name)).as_posix()


def find_inputs(args: Iterable[Path], pattern: str = "*") -> list[tuple[Path, str]]:
    """(file, key) of every scan: files as given, folders searched recursively for files
    matching ``pattern`` with a point-file suffix. Raises :class:`OptionError` for two inputs
    with one key, or none at all."""
    found: dict[str, Path] = {}
    for arg in args:
        arg = Path(arg)
        if arg.is_dir():
            files = [(p, scan_key(p, arg)) for p in sorted(arg.rglob(pattern))
                     if p.is_file() and p.suffix.lower() in SUFFIXES]
            if not files:
                raise BadFileError(arg, f"holds no point files matching {pattern!r} "
                                        f"({', '.join(SUFFIXES)})")
        else:
            files = [(arg, scan_key(arg))]
        for path, key in files:
            if key in found and found[key] != path:
                raise OptionError(path, f"would write the same outputs ({key}.label) as "
                                        f"{found[key]}; predict them into separate --out "
                                        "folders")
            found[key] = path
    if not found:
        raise OptionError("INPUTS", "no point files given")
    return [(path, key) for key, path in found.items()]


def predict_files(checkpoint_path: str | Path, inputs: list[tuple[Path, str]], out: Path,
                  native: bool = False, save_probs: bool = False, device: str = "auto",
                  on_file: Callable[[Path], None] | None = None) -> list[Path]:
    """Predict every (file, key) of :func:`find_inputs`, one at a time: write ``out/KEY.label``
    (uint32 unified ids, or with ``native`` the training dataset's raw ids) and, with
    ``save_probs``, ``out/KEY.probs.npy`` (N, C) float32. Each file is written whole (temp +
    rename); a bad scan stops the run there, naming it, with the earlier ones written."""
    predictor = Predictor.load(checkpoint_path, device)
    for path, _ in inputs:
        if path.suffix.lower() not in SUFFIXES:  # before the first prediction
            raise BadFileError(path, f"unknown point file type {path.suffix!r} "
                                     f"(pcal reads {', '.join(SUFFIXES)})")
    written = []
    for path, key in inputs:
        logits = predictor.logits(read_point_file(path))
        pred = predicted_ids(logits).astype(np.uint32)
        label_path = out / f"{key}.label"
        kitti.write_labels(label_path, predictor.task.raw_ids[pred] if native else pred)
        written.append(label_path)
        if save_probs:
            probs_path = out / f"{key}{PROBS_SUFFIX}"
            with atomic_path(probs_path) as tmp, open(tmp, "wb") as f:
                np.save(f, torch.softmax(logits, 1).cpu().numpy().astype(np.float32))
            written.append(probs_path)
        if on_file is not None:
            on_file(path)
    return written
