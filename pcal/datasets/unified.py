"""A converted dataset (KITTI layout + ``pcal.yaml``), listed by split and loaded lazily."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np

from pcal.datasets import kitti
from pcal.datasets.manifest import Manifest, read_manifest
from pcal.datasets.scan import Scan, check_label_count, check_labels, check_points
from pcal.errors import BadFileError, OptionError


class UnifiedDataset:
    """Scans of a converted dataset at ``root``.

    Nothing is read until asked for: the manifest on first use, each scan's files (memory-mapped)
    by :meth:`load`.

    Example (on a dataset made by ``pcal convert``)::

        ds = UnifiedDataset("kitti_u")
        scan = ds.load(ds.scan_ids("train")[0])   # scan.points: (N, 4) float32, memory-mapped
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    @cached_property
    def manifest(self) -> Manifest:
        """The dataset's manifest (read and checked on first use)."""
        return read_manifest(self.root)

    @property
    def splits(self) -> list[str]:
        """Split names, as the manifest lists them."""
        return list(self.manifest.splits)

    def scan_ids(self, split: str | None = None) -> list[str]:
        """``"SEQUENCE/NNNNNN"`` ids of the scans in ``split`` (all splits when None)."""
        if split is not None and split not in self.manifest.splits:
            raise OptionError("--split", f"{self.root} has no split {split!r} "
                                         f"(it has {', '.join(self.manifest.splits)})")
        names = [split] if split is not None else self.splits
        return [f"{seq}/{path.stem}"
                for name in names for seq in self.manifest.splits[name]
                for path in kitti.list_scans(self.root, seq)]

    def paths(self, scan_id: str) -> tuple[Path, Path]:
        """The ``.bin`` and ``.label`` paths of ``scan_id``; raises if the scan is not there."""
        sequence, _, index = scan_id.partition("/")
        if not (sequence and index.isdigit()):
            raise OptionError("--scan", f"{scan_id!r} is not a scan id of the form SS/NNNNNN")
        points = kitti.scan_path(self.root, sequence, index)
        if not points.is_file():
            raise BadFileError(self.root, f"has no scan {scan_id} (no file {points})")
        return points, kitti.label_path(self.root, sequence, index)

    def hard_linked_scans(self) -> int:
        """The scans whose point file has other names too (``pcal convert``'s hard links to
        the source's files)."""
        return sum(self.paths(scan_id)[0].stat().st_nlink > 1 for scan_id in self.scan_ids())

    def load(self, scan_id: str, with_labels: bool = True) -> Scan:
        """Load one scan: memory-mapped float32 (N, 4) points and int64 unified labels, checked
        (finite, in range; labels 0..C)."""
        points_path, labels_path = self.paths(scan_id)
        points = kitti.read_points(points_path)
        check_points(points_path, points)
        labels = None
        if with_labels:
            raw = kitti.read_labels(labels_path)
            check_label_count(labels_path, len(raw), len(points))
            labels = kitti.semantic(raw).astype(np.int64)
            check_labels(labels_path, labels, self.manifest.num_classes)
        return Scan(scan_id=scan_id, points=points, labels=labels)

    def __len__(self) -> int:
        return len(self.scan_ids())


def read_unified_labels(path: str | Path, num_points: int, num_classes: int) -> np.ndarray:
    """The semantic ids of a ``.label`` file of unified ids (``pcal predict``'s, say),
    checked: one per point of its scan, each in 0..``num_classes``."""
    labels = kitti.semantic(kitti.read_labels(path)).astype(np.int64)
    check_label_count(path, len(labels), num_points)
    check_labels(path, labels, num_classes)
    return labels

