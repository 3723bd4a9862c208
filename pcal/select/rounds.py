"""Selection and annotation rounds over a dataset split, recorded in a label store."""

from __future__ import annotations

import shutil
import time
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pcal.datasets import kitti
from pcal.datasets.scan import Scan
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import BadFileError, OptionError
from pcal.fileio import NUMPY_READ_ERRORS
from pcal.select.options import DEFAULT_GRID, RoundOptions, SelectionGrid
from pcal.select.store import (
    LabelStore,
    Round,
    RunBudget,
    ScanLabels,
    ScanQueries,
    Totals,
    voxels_of_queries,
)
from pcal.select.strategies import STRATEGIES, select_top_k
from pcal.voxel import VoxelMap, capped

#: scan -> (N, C) probabilities (unified classes 1..C in column order).
ProbabilitySource = Callable[[Scan], np.ndarray]


def scan_rng(seed: int, round_: int, scan_id: str) -> np.random.Generator:
    """The generator of one scan's selection: the same whatever order scans are visited in."""
    return np.random.default_rng([seed, round_, zlib.crc32(scan_id.encode())])


def taken_voxels(voxels: VoxelMap, record: ScanLabels) -> np.ndarray:
    """(V,) bool: voxels holding a labelled point or already queried."""
    taken = np.bincount(voxels.inverse, weights=record.labelled,
                        minlength=voxels.num_voxels) > 0
    taken[voxels_of_queries(voxels, record.queries)] = True
    return taken


def open_store(dataset: UnifiedDataset, store: LabelStore, split: str, grid: SelectionGrid,
               run: RunBudget | None = None) -> int:
    """Create or check the store (on ``grid``, of training run ``run`` or of none) for a new
    round; returns that round's number."""
    if not dataset.scan_ids(split):
        raise OptionError("--split", f"{dataset.root} has no scans in split {split!r}")
    store.create_or_check(dataset, split, grid, run)
    if store.open_round() is not None:
        raise OptionError(store.root, f"round {store.open_round().round} has open queries: "
                                      "annotate them (pcal annotate) before the next round")
    return len(store.rounds) + 1


def select_scans(dataset: UnifiedDataset, store: LabelStore, round_: int, scan_ids: list[str],
                 options: RoundOptions, probabilities: ProbabilitySource | None,
                 on_scan: Callable[[], None] | None = None) -> tuple[int, int]:
    """Choose and record round ``round_``'s queries in ``scan_ids`` (not committed yet).

    Returns (voxels, points) queried. Each scan's choice depends only on (seed, round, scan),
    so processes can share the scans out and get the same queries.
    """
    queried, queried_points = 0, 0
    for scan_id in scan_ids:
        scan = dataset.load(scan_id, with_labels=False)
        probs = None if options.needs_no_model else probabilities(scan)
        queries, points = select_scan(store, scan, dataset, round_, options, probs)
        store.save_scan(queries.record)
        queried += len(queries)
        queried_points += points
        if on_scan is not None:
            on_scan()
    return queried, queried_points


def select_scan(store: LabelStore, scan: Scan, dataset: UnifiedDataset, round_: int,
                options: RoundOptions, probs: np.ndarray | None) -> tuple[ScanQueries, int]:
    """Round ``round_``'s new queries of one scan, chosen from its (N, C) ``probs`` and added
    to its record (not saved), located among its points; and the number of points they query.

    Only the first points of each voxel (the store's point cap) are scored and queried.
    """
    voxels, kept = store.voxels_of(scan)
    record = store.load_scan(scan.scan_id, scan.num_points)
    scored = capped(voxels, kept)
    if probs is not None:
        probs = _checked(probs, scan, dataset)[kept]
    rng = scan_rng(options.seed, round_, scan.scan_id)
    scores = STRATEGIES[options.strategy](scored, probs, record.labelled[kept], rng,
                                          options.reduce)
    chosen = select_top_k(scores, ~taken_voxels(voxels, record), options.per_round, rng)
    record.add_queries(round_, voxels.coords[chosen])
    queries = ScanQueries(record, record.queries[len(record.queries) - len(chosen):], voxels,
                          chosen, kept)
    return queries, int(scored.counts[chosen].sum())


def select_round(dataset: UnifiedDataset, store: LabelStore, options: RoundOptions,
                 probabilities: ProbabilitySource | None,
                 grid: SelectionGrid = DEFAULT_GRID, split: str = "train",
                 on_scan: Callable[[], None] | None = None) -> Round:
    """Choose ``options.per_round`` new voxels of ``grid`` in every scan of ``split`` and
    commit them as a round.

    Returns the round's record (also appended to the store's index). Holds the store's lock
    throughout: a second writer is refused, naming this process.
    """
    options.check(probabilities)
    grid.check()
    made_here = not store.root.exists()
    with store.locked():
        try:
            round_ = open_store(dataset, store, split, grid)
            start = time.perf_counter()
            queried, points = select_scans(dataset, store, round_, dataset.scan_ids(split),
                                           options, probabilities, on_scan)
            return store.commit_round(dataset, round_entry(round_, options, queried, points,
                                                           start))
        except BaseException:
            if made_here:  # a first round that failed leaves no empty store behind
                shutil.rmtree(store.root, ignore_errors=True)
            raise


def round_entry(round_: int, options: RoundOptions, queried: int, points: int,
                start: float) -> Round:
    """The index's record of a round selected since ``start`` (a perf_counter time)."""
    return Round(round_, options.strategy, options.per_round, options.reduce, options.seed,
                 queried, points, seconds=round(time.perf_counter() - start, 3))


def _checked(probs: np.ndarray, scan: Scan, dataset: UnifiedDataset) -> np.ndarray:
    num_classes = dataset.manifest.num_classes
    if probs.ndim != 2 or probs.shape != (scan.num_points, num_classes):
        raise BadFileError(scan.scan_id, f"probabilities have shape {probs.shape}, expected "
                                         f"({scan.num_points}, {num_classes})")
    if not np.isfinite(probs).all():  # a diverged or overflowed model: never skip the scan
        bad = int((~np.isfinite(probs)).any(axis=1).sum())
        raise BadFileError(scan.scan_id, f"probabilities hold NaN or inf at {bad} of "
                                         f"{scan.num_points} points (did training diverge?)")
    return probs


def check_probabilities(path: str | Path, probs: np.ndarray) -> None:
    """Raise :class:`BadFileError` unless ``probs`` (N, C) are finite, in [0, 1] and each row
    sums to 1 (within 1e-3)."""
    if probs.dtype.kind not in "fiu":
        raise BadFileError(path, f"probabilities must be numbers, not {probs.dtype}")
    if not np.isfinite(probs).all():
        raise BadFileError(path, "probabilities hold NaN or inf")
    if probs.size and (probs.min() < 0 or probs.max() > 1):
        raise BadFileError(path, f"probabilities lie outside [0, 1] ({probs.min():g} to "
                                 f"{probs.max():g})")
    sums = probs.sum(axis=1, dtype=np.float64)
    off = np.flatnonzero(np.abs(sums - 1) > 1e-3)
    if len(off):
        raise BadFileError(path, f"probability rows must sum to 1; row {off[0]} sums to "
                                 f"{sums[off[0]]:g} ({len(off)} rows off)")


def probabilities_from_dir(root: Path) -> ProbabilitySource:
    """Probabilities saved as ``ROOT/SS/NNNNNN.probs.npy`` (as ``pcal predict --save-probs``
    writes them) or ``ROOT/SS/NNNNNN.npy``, (N, C) float."""

    def read(scan: Scan) -> np.ndarray:
        saved, plain = (Path(root) / f"{scan.scan_id}{suffix}" for suffix in (".probs.npy", ".npy"))
        path = saved if saved.is_file() else plain
        try:
            probs = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise BadFileError(path, "no such probabilities file") from None
        except NUMPY_READ_ERRORS as e:
            raise BadFileError(path, f"not a readable .npy array ({e})") from None
        if probs.ndim != 2:
            raise BadFileError(path, f"expected (N, C) probabilities, got shape {probs.shape}")
        check_probabilities(path, probs)
        return probs.astype(np.float32, copy=False)

    return read


#: A source of annotations: (scan, its record, (N,) bool "in an open queried voxel") ->
#: (N,) unified labels, or None where it has none for this scan.
LabelSource = Callable[[Scan, ScanLabels, np.ndarray], np.ndarray | None]


def oracle(scan: Scan, record: ScanLabels, inside: np.ndarray) -> np.ndarray:
    """The simulated annotator: ground truth."""
    return scan.labels


def labels_from_dir(root: Path, num_classes: int) -> LabelSource:
    """A human annotator's ``ROOT/SS/NNNNNN.label`` files (uint32, unified ids in the low 16
    bits, one per point of the scan). Only the queried points are taken; a label on any other
    point (other than the same label it already has) is refused."""

    if not Path(root).is_dir():
        raise BadFileError(root, "no such folder of imported labels")

    def read(scan: Scan, record: ScanLabels, inside: np.ndarray) -> np.ndarray | None:
        path = Path(root) / f"{scan.scan_id}.label"
        if not path.exists():
            return None
        if not path.is_file():
            raise BadFileError(path, "is not a file (a .label file of the scan's labels)")
        labels = kitti.semantic(kitti.read_labels(path)).astype(np.int64)
        if len(labels) != scan.num_points:
            raise BadFileError(path, f"has {len(labels)} labels but scan {scan.scan_id} has "
                                     f"{scan.num_points} points")
        if labels.max(initial=0) > num_classes:
            raise BadFileError(path, f"holds label {labels.max()} outside 0..{num_classes}")
        known = record.labelled & (labels == record.labels)
        outside = np.flatnonzero((labels != 0) & ~inside & ~known)
        if len(outside):
            raise BadFileError(path, f"scan {scan.scan_id}: {len(outside)} labels outside the "
                                     f"queried voxels (first at point {outside[0]})")
        return labels

    return read


def annotate_round(dataset: UnifiedDataset, store: LabelStore, source: LabelSource,
                   on_scan: Callable[[], None] | None = None) -> dict:
    """Label the open queries of the store from ``source``; returns the store's totals.

    Imported labels outside the queried voxels are refused (naming the scan). A scan whose
    source has no labels keeps its queries open. Every scan's labels are read and checked
    before any record is written; the store's lock is held throughout.
    """
    with store.locked():
        store.check(dataset)
        answered = []
        for scan_id in dataset.scan_ids(store.split):
            answered.append(_answer(dataset.load(scan_id), store, source))
            if on_scan is not None:
                on_scan()
        store.begin_annotation()
        totals = Totals(dataset.manifest.class_names)
        for record, changed in answered:
            if changed:
                store.save_scan(record)
            totals.add(record)
        store.mark_annotated(totals)
        return store.totals


def _answer(scan: Scan, store: LabelStore, source: LabelSource) -> tuple[ScanLabels, bool]:
    """The scan's record with its open queries labelled from ``source`` (not saved), and
    whether it changed."""
    queries = store.open_query_points(scan)
    labels = source(scan, queries.record, queries.mask) if len(queries) else None
    if labels is None:
        return queries.record, False
    answer_queries(queries, labels)
    return queries.record, True


def answer_queries(queries: ScanQueries, labels: np.ndarray) -> None:
    """Label each of ``queries``' points with its entry of the scan's (N,) ``labels``."""
    for q, row in enumerate(queries.rows):
        points = queries.points(q)
        queries.record.annotate(int(row[0]), row[1:4], points, labels[points])
