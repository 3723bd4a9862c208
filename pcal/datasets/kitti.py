"""The SemanticKITTI layout, shared by SemanticKITTI, SemanticPOSS, SynLiDAR and pcal's own layout.

``ROOT/sequences/SS/velodyne/NNNNNN.bin`` holds float32 x, y, z, remission;
``ROOT/sequences/SS/labels/NNNNNN.label`` holds uint32 (semantic = low 16 bits, instance = high 16).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pcal.datasets.binfiles import read_records
from pcal.fileio import atomic_write_array

POINT_COLUMNS = 4
SEMANTIC_MASK = 0xFFFF


def sequences_dir(root: str | Path) -> Path:
    """``ROOT/sequences``."""
    return Path(root) / "sequences"


def scan_path(root: str | Path, sequence: str, index: int | str) -> Path:
    """Path of scan ``index`` of ``sequence`` (``.../velodyne/NNNNNN.bin``)."""
    return sequences_dir(root) / sequence / "velodyne" / f"{int(index):06d}.bin"


def label_path(root: str | Path, sequence: str, index: int | str) -> Path:
    """Path of the label file of a scan (``.../labels/NNNNNN.label``)."""
    return sequences_dir(root) / sequence / "labels" / f"{int(index):06d}.label"


def list_sequences(root: str | Path) -> list[str]:
    """Sorted names of the folders under ``ROOT/sequences``."""
    seq_dir = sequences_dir(root)
    if not seq_dir.is_dir():
        return []
    return sorted(p.name for p in seq_dir.iterdir() if p.is_dir())


def list_scans(root: str | Path, sequence: str) -> list[Path]:
    """Sorted ``.bin`` scans of one sequence."""
    return sorted((sequences_dir(root) / sequence / "velodyne").glob("*.bin"))


def find_label(scan: Path) -> Path | None:
    """The label file of ``scan``: in ``labels/`` or, as some samples ship them, beside it."""
    for candidate in (scan.parent.parent / "labels" / f"{scan.stem}.label",
                      scan.with_suffix(".label")):
        if candidate.is_file():
            return candidate
    return None


def read_points(path: str | Path) -> np.ndarray:
    """Memory-map a KITTI ``.bin`` as float32 (N, 4)."""
    return read_records(path, np.float32, POINT_COLUMNS)


def read_labels(path: str | Path) -> np.ndarray:
    """Memory-map a ``.label`` file as uint32 (N,)."""
    return read_records(path, np.uint32)


def semantic(labels: np.ndarray) -> np.ndarray:
    """The semantic ids (low 16 bits) of uint32 labels."""
    return labels & SEMANTIC_MASK


def write_points(path: str | Path, points: np.ndarray) -> None:
    """Write (N, 4) points as float32 ``.bin`` atomically."""
    atomic_write_array(path, np.asarray(points, dtype=np.float32).reshape(-1, POINT_COLUMNS))


def write_labels(path: str | Path, labels: np.ndarray) -> None:
    """Write labels as uint32 ``.label`` atomically."""
    atomic_write_array(path, np.asarray(labels, dtype=np.uint32))


def write_scan(root: str | Path, sequence: str, index: int, points: np.ndarray,
               labels: np.ndarray | None = None) -> Path:
    """Write one scan (and its labels, if given) in the KITTI layout; returns the scan path."""
    path = scan_path(root, sequence, index)
    write_points(path, points)
    if labels is not None:
        write_labels(label_path(root, sequence, index), labels)
    return path
