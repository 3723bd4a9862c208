"""The label store: what has been queried and annotated, per scan and in total.

``STORE/store.json`` is the index (format, dataset, split, voxel size, the committed rounds and
totals); ``STORE/scans/SS/NNNNNN.npz`` holds one scan's queries (round, voxel key i, j, k,
annotated flag), its annotated labels (unified ids, 0 elsewhere) and, per point, the round it
was labelled in (0 = unlabelled: the mask, the round and the history in one array). Every file
is written atomically, the index last: queries of a round that the index does not list (a
round interrupted before its commit) are ignored when read, so the previous round stays intact.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from pcal.datasets.unified import UnifiedDataset
from pcal.errors import ManifestError, OptionError
from pcal.fileio import atomic_write_bytes, atomic_write_text

FORMAT = 1
INDEX_NAME = "store.json"


@dataclass
class ScanLabels:
    """One scan's record: ``queries`` (Q, 5) int64 rows of (round, i, j, k, annotated)."""

    scan_id: str
    queries: np.ndarray
    labels: np.ndarray
    labelled_round: np.ndarray

    @classmethod
    def empty(cls, scan_id: str, num_points: int) -> ScanLabels:
        """A scan with nothing queried or labelled yet."""
        return cls(scan_id, np.zeros((0, 5), np.int64), np.zeros(num_points, np.uint16),
                   np.zeros(num_points, np.uint16))

    @property
    def labelled(self) -> np.ndarray:
        """(N,) bool: points with a label."""
        return self.labelled_round > 0

    @property
    def open_queries(self) -> np.ndarray:
        """Queries not annotated yet."""
        return self.queries[self.queries[:, 4] == 0]

    def add_queries(self, round_: int, voxel_coords: np.ndarray) -> None:
        """Record new (not yet annotated) queries of ``round_``."""
        rows = np.column_stack([np.full(len(voxel_coords), round_), voxel_coords,
                                np.zeros(len(voxel_coords))]).astype(np.int64)
        self.queries = np.concatenate([self.queries, rows])

    def annotate(self, round_: int, key: np.ndarray, points: np.ndarray,
                 labels: np.ndarray) -> None:
        """Label ``points`` (indices) with ``labels`` as the answer to query (round_, key)."""
        match = (self.queries[:, 0] == round_) & np.all(self.queries[:, 1:4] == key, axis=1)
        self.queries[match, 4] = 1
        self.labels[points] = labels
        self.labelled_round[points] = round_

    def to_bytes(self) -> bytes:
        """The record as a compressed .npz."""
        buffer = io.BytesIO()
        np.savez_compressed(buffer, queries=self.queries, labels=self.labels,
                            labelled_round=self.labelled_round)
        return buffer.getvalue()


class LabelStore:
    """The label store at ``root`` for one dataset split and selection voxel size."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    @property
    def index_path(self) -> Path:
        """``STORE/store.json``."""
        return self.root / INDEX_NAME

    def exists(self) -> bool:
        """Whether the store has an index."""
        return self.index_path.is_file()

    @cached_property
    def index(self) -> dict:
        """The index (read and checked on first use)."""
        try:
            index = json.loads(self.index_path.read_text())
        except FileNotFoundError:
            raise ManifestError(self.index_path, "no such file (not a pcal label store)") from None
        except (OSError, json.JSONDecodeError) as e:
            raise ManifestError(self.index_path, f"unreadable label store index ({e})") from None
        if not isinstance(index, dict) or index.get("format") != FORMAT:
            raise ManifestError(self.index_path, f"not a label store of format {FORMAT}")
        return index

    @staticmethod
    def identity(dataset: UnifiedDataset, split: str) -> dict:
        """What ties a store to a dataset split."""
        m = dataset.manifest
        return {"task": m.task, "source_path": m.source_path, "split": split,
                "scans": len(dataset.scan_ids(split)), "classes": m.class_names}

    def create_or_check(self, dataset: UnifiedDataset, split: str, voxel_size: float) -> None:
        """Create the index for this dataset split and voxel size, or check it matches."""
        identity = self.identity(dataset, split)
        if not self.exists():
            if self.root.is_dir() and any(self.root.iterdir()):
                raise OptionError(self.root, "is not empty and is not a label store")
            self.__dict__["index"] = {"format": FORMAT, "dataset": identity,
                                      "voxel_size": voxel_size, "rounds": [], "totals": {}}
            self.write_index()
            return
        self.check(dataset, split, voxel_size)

    def check(self, dataset: UnifiedDataset, split: str | None = None,
              voxel_size: float | None = None) -> None:
        """Refuse a store made for another dataset (or split, or voxel size)."""
        index = self.index
        identity = self.identity(dataset, split or index["dataset"]["split"])
        made_for = index["dataset"]
        if made_for != identity:
            changed = sorted(k for k in identity if made_for.get(k) != identity[k])
            raise OptionError(self.root, f"was made for another dataset ({', '.join(changed)} "
                                         f"differ: {made_for.get('source_path')}, split "
                                         f"{made_for.get('split')})")
        if voxel_size is not None and index["voxel_size"] != voxel_size:
            raise OptionError(self.root, f"was made with voxel size {index['voxel_size']}, not "
                                         f"{voxel_size}")

    @property
    def voxel_size(self) -> float:
        """The selection voxel size."""
        return float(self.index["voxel_size"])

    @property
    def split(self) -> str:
        """The dataset split the store labels."""
        return self.index["dataset"]["split"]

    @property
    def rounds(self) -> list[dict]:
        """The committed rounds, oldest first."""
        return self.index["rounds"]

    def open_round(self) -> dict | None:
        """The last round if its queries are not all annotated yet."""
        if self.rounds and not self.rounds[-1]["annotated"]:
            return self.rounds[-1]
        return None

    def scan_path(self, scan_id: str) -> Path:
        """``STORE/scans/SS/NNNNNN.npz``."""
        return self.root / "scans" / f"{scan_id}.npz"

    def load_scan(self, scan_id: str, num_points: int) -> ScanLabels:
        """One scan's record, without the queries of uncommitted rounds."""
        path = self.scan_path(scan_id)
        if not path.is_file():
            return ScanLabels.empty(scan_id, num_points)
        try:
            with np.load(path) as data:
                record = ScanLabels(scan_id, data["queries"], data["labels"],
                                    data["labelled_round"])
        except (OSError, KeyError, ValueError) as e:
            raise ManifestError(path, f"unreadable label store record ({e})") from None
        if len(record.labels) != num_points:
            raise ManifestError(path, f"has {len(record.labels)} points, the scan {num_points}")
        committed = len(self.rounds)
        keep = record.queries[:, 0] <= committed
        record.queries = record.queries[keep]
        stale = record.labelled_round > committed
        record.labels[stale], record.labelled_round[stale] = 0, 0
        return record

    def save_scan(self, record: ScanLabels) -> None:
        """Write one scan's record atomically."""
        atomic_write_bytes(self.scan_path(record.scan_id), record.to_bytes())

    def write_index(self) -> None:
        """Write the index atomically (the commit point of every change)."""
        atomic_write_text(self.index_path, json.dumps(self.index, indent=2), fsync=True)


@dataclass
class Totals:
    """Dataset-level counts over the store's scans."""

    class_names: list[str]
    scans: int = 0
    points: int = 0
    labelled_points: int = 0
    annotated_voxels: int = 0
    open_voxels: int = 0
    voxels_per_scan_max: int = 0
    class_counts: np.ndarray | None = None

    def add(self, record: ScanLabels) -> None:
        """Count one scan's record."""
        annotated = int((record.queries[:, 4] == 1).sum())
        self.scans += 1
        self.points += len(record.labels)
        self.labelled_points += int(record.labelled.sum())
        self.annotated_voxels += annotated
        self.open_voxels += int((record.queries[:, 4] == 0).sum())
        self.voxels_per_scan_max = max(self.voxels_per_scan_max, annotated)
        counts = np.bincount(record.labels[record.labelled], minlength=len(self.class_names) + 1)
        self.class_counts = counts if self.class_counts is None else self.class_counts + counts

    def to_dict(self) -> dict:
        """Plain data for the index and JSON output."""
        counts = self.class_counts if self.class_counts is not None else \
            np.zeros(len(self.class_names) + 1, np.int64)
        return {
            "scans": self.scans, "points": self.points, "labelled_points": self.labelled_points,
            "labelled_share": self.labelled_points / self.points if self.points else 0.0,
            "annotated_voxels": self.annotated_voxels, "open_voxels": self.open_voxels,
            "voxels_per_scan": self.annotated_voxels / self.scans if self.scans else 0.0,
            "voxels_per_scan_max": self.voxels_per_scan_max,
            "class_counts": {n: int(c) for n, c in zip(["ignored", *self.class_names], counts)},
        }
