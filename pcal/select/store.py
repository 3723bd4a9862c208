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
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from pcal.datasets import kitti
from pcal.datasets.scan import Scan
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import ManifestError, OptionError, first_line
from pcal.fileio import (
    NUMPY_READ_ERRORS,
    atomic_write_bytes,
    atomic_write_text,
    exclusive,
    parse_json,
    read_text,
    remove_leftover_temps,
)
from pcal.schema import from_dict
from pcal.select.options import SelectionGrid
from pcal.voxel import (
    COORD_LIMIT,
    ROUNDINGS,
    VoxelMap,
    check_point_cap,
    first_points,
    pack,
    point_cap,
    voxel_bounds,
    voxelize,
)

FORMAT = 2
#: The format before stores recorded their run (read as a store of no run, written as 2).
LEGACY_FORMAT = 1
INDEX_NAME = "store.json"


@dataclass
class StoreDataset:
    """What ties a store to a dataset split (:meth:`LabelStore.identity`): the task, the
    converted dataset's source, the split, its scan count and the class names."""

    task: str
    source_path: str
    split: str
    scans: int
    classes: list[str]


@dataclass
class TotalsRecord:
    """The index's ``totals`` once counted (:meth:`Totals.to_dict`; ``{}`` while not)."""

    scans: int
    points: int
    labelled_points: int
    labelled_share: float
    annotated_voxels: int
    open_voxels: int
    voxels_per_scan: float
    voxels_per_scan_max: int
    class_counts: dict[str, int]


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

    def reopen(self, round_: int, key: np.ndarray, points: np.ndarray) -> None:
        """Undo :meth:`annotate`: query (round_, key) open again, ``points`` unlabelled."""
        match = (self.queries[:, 0] == round_) & np.all(self.queries[:, 1:4] == key, axis=1)
        self.queries[match, 4] = 0
        self.labels[points] = 0
        self.labelled_round[points] = 0

    def to_bytes(self) -> bytes:
        """The record as a compressed .npz."""
        buffer = io.BytesIO()
        np.savez_compressed(buffer, queries=self.queries, labels=self.labels,
                            labelled_round=self.labelled_round)
        return buffer.getvalue()


@dataclass
class Round:
    """The index's record of one committed selection round (``mode``: which forward pass
    scored it, see :data:`pcal.select.rounds.SELECT_MODES`)."""

    round: int
    strategy: str
    per_round: int
    reduce: str
    seed: int
    queried_voxels: int
    queried_points: int
    annotated: bool = False
    seconds: float = 0.0
    mode: str = "eval"


@dataclass
class RunBudget:
    """The training run a store belongs to (``out``, its folder) and the budget it spends:
    ``budget`` voxels per scan in ``rounds`` rounds."""

    out: str
    budget: int
    rounds: int


@dataclass
class StoreIndex:
    """``store.json``: the dataset split it labels (``dataset``: task, source_path, split,
    scans, classes), the selection grid, the points per voxel that a query covers
    (:func:`pcal.voxel.point_cap`), the committed rounds, the totals, ``run`` (the training
    run that owns the store, None for a store of ``pcal select``) and ``data``, the converted
    dataset's folder when the store was made (shown, not checked: it may move)."""

    dataset: dict
    voxel_size: float
    rounding: str = "floor"
    point_cap: int | str = "all"
    rounds: list[Round] = field(default_factory=list)
    totals: dict = field(default_factory=dict)
    data: str | None = None
    run: RunBudget | None = None
    format: int = FORMAT

    @classmethod
    def from_dict(cls, data: dict, path: Path) -> StoreIndex:
        """The index from its JSON data, every key required and checked; raises
        :class:`ManifestError` naming ``path`` and the key."""
        if not isinstance(data, dict) or data.get("format") not in (LEGACY_FORMAT, FORMAT):
            raise ManifestError(path, f"not a label store of format {FORMAT}")
        if data["format"] == LEGACY_FORMAT and "run" not in data:
            data = {**data, "run": None, "format": FORMAT}  # format 1 recorded no run
        index = from_dict(cls, data, path, "label store index", required=True)
        index.rounds = [from_dict(Round, r, path, "label store round", required=True)
                        for r in index.rounds]
        from_dict(StoreDataset, index.dataset, path, "label store dataset", required=True)
        if not 0 < index.voxel_size < float("inf") or index.rounding not in ROUNDINGS:
            raise ManifestError(path, f"invalid label store index: voxel_size "
                                      f"{index.voxel_size}, rounding {index.rounding!r}")
        try:
            check_point_cap("point_cap", index.point_cap)
        except OptionError as e:
            raise ManifestError(path, f"invalid label store index: {e.reason}") from None
        numbers = [r.round for r in index.rounds]
        if numbers != list(range(1, len(numbers) + 1)):
            raise ManifestError(path, f"invalid label store index: rounds are numbered "
                                      f"{numbers}, not 1..{len(numbers)}")
        if index.totals:
            _check_counts(path, from_dict(TotalsRecord, index.totals, path,
                                          "label store totals", required=True),
                          index.dataset["classes"])
        if index.run is not None:
            index.run = run = from_dict(RunBudget, index.run, path, "label store run",
                                        required=True)
            if run.budget < 1 or run.rounds < 1:
                raise ManifestError(path, f"invalid label store run: budget {run.budget} in "
                                          f"{run.rounds} rounds")
        return index

    def to_dict(self) -> dict:
        """Plain data for ``store.json`` (the format first)."""
        data = asdict(self)
        return {"format": data.pop("format"), **data}

    @property
    def split(self) -> str:
        """The dataset split the store labels."""
        return self.dataset["split"]


@dataclass
class ScanQueries:
    """Queries of one scan (rows of its record) and where they are among its points.

    ``voxels`` is the scan's selection grid (None where there are no rows), ``voxel_index``
    the voxel (into ``voxels``) of each row, and ``kept`` (N,) the points a query covers (each
    voxel's first points up to the store's point cap).
    """

    record: ScanLabels
    rows: np.ndarray
    voxels: VoxelMap | None
    voxel_index: np.ndarray
    kept: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def mask(self) -> np.ndarray:
        """(N,) bool: the queried points (of the queried voxels, within the point cap)."""
        if self.voxels is None:
            return np.zeros(len(self.record.labels), dtype=bool)
        return np.isin(self.voxels.inverse, self.voxel_index) & self.kept

    def points(self, q: int) -> np.ndarray:
        """Point indices that query ``q`` covers."""
        return np.flatnonzero((self.voxels.inverse == self.voxel_index[q]) & self.kept)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Each queried voxel's (min corner, max corner), (Q, 3) float64 in metres."""
        if self.voxels is None:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return voxel_bounds(self.rows[:, 1:4], self.voxels.size, self.voxels.rounding)


def voxels_of_queries(voxels: VoxelMap, queries: np.ndarray) -> np.ndarray:
    """Voxel indices (into ``voxels``) of query rows (round, i, j, k, ...)."""
    if len(queries) == 0:
        return np.zeros(0, dtype=np.int64)
    keys = voxels.keys
    wanted = pack(queries[:, 1:4])
    index = np.searchsorted(keys, wanted)
    if np.any(index >= len(keys)) or np.any(keys[np.minimum(index, len(keys) - 1)] != wanted):
        raise OptionError("--store", "a stored query names a voxel the scan does not have "
                                     "(was the dataset converted again?)")
    return index


class LabelStore:
    """The label store at ``root`` for one dataset split and selection voxel size.

    The index is read on first use and kept; :meth:`reload` reads it again (after another
    process committed). Every change writes it atomically: that write is the commit point.
    Writers hold :meth:`locked`, so that two processes never change one store at once.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._lock_depth = 0

    @contextmanager
    def locked(self) -> Iterator[LabelStore]:
        """Hold the store's lock for the block, with the index read afresh; raises
        :class:`~pcal.errors.BusyError` naming the process that holds it. Reentrant within
        this object (a round's selection and its annotation share one hold)."""
        if self._lock_depth:
            self._lock_depth += 1
            try:
                yield self
            finally:
                self._lock_depth -= 1
            return
        with exclusive(self.root):
            self._lock_depth = 1
            remove_leftover_temps(self.root)  # a killed writer's, now that none writes
            try:
                yield self.reload()
            finally:
                self._lock_depth = 0

    @property
    def index_path(self) -> Path:
        """``STORE/store.json``."""
        return self.root / INDEX_NAME

    def exists(self) -> bool:
        """Whether the store has an index."""
        return self.index_path.is_file()

    @cached_property
    def index(self) -> StoreIndex:
        """The index (read and checked on first use)."""
        if not self.index_path.is_file():
            raise ManifestError(self.index_path, "no such file (not a pcal label store)")
        data = parse_json(self.index_path, read_text(self.index_path), ManifestError)
        return StoreIndex.from_dict(data, self.index_path)

    def reload(self) -> LabelStore:
        """Forget the index read so far (the next use reads it again); returns self."""
        self.__dict__.pop("index", None)
        return self

    @staticmethod
    def identity(dataset: UnifiedDataset, split: str) -> dict:
        """What ties a store to a dataset split."""
        m = dataset.manifest
        return asdict(StoreDataset(m.task, m.source_path, split, len(dataset.scan_ids(split)),
                                   m.class_names))

    def create_or_check(self, dataset: UnifiedDataset, split: str, grid: SelectionGrid,
                        run: RunBudget | None = None) -> None:
        """Create the index for this dataset split, selection grid and owning ``run`` (None:
        a store of ``pcal select``), or check it matches."""
        if not self.exists():
            if self.root.is_dir() and any(self.root.iterdir()):
                raise OptionError(self.root, "is not empty and is not a label store")
            self.__dict__["index"] = StoreIndex(self.identity(dataset, split),
                                                grid.voxel_size, grid.rounding,
                                                grid.point_cap, data=str(dataset.root),
                                                run=run)
            self._write_index()
            return
        self.check(dataset, split, grid)
        self.check_owner(run)

    def check_owner(self, run: RunBudget | None) -> None:
        """Refuse a selection that is not the owning run's: ``pcal select`` (``run`` None)
        on a run's store, a run of another budget, or a store past ``run``'s budget. A run
        whose folder moved takes its store along (the new folder is recorded)."""
        owner = self.index.run
        if run is None:
            if owner is not None:
                raise OptionError(self.root, f"belongs to the training run {owner.out} "
                                             f"(budget {owner.budget} voxels per scan in "
                                             f"{owner.rounds} rounds), which selects its "
                                             "rounds itself: continue it with pcal train "
                                             "--resume")
            return
        if owner is not None and (owner.budget, owner.rounds) != (run.budget, run.rounds):
            raise OptionError(self.root, f"was made by a run with a budget of {owner.budget} "
                                         f"voxels per scan in {owner.rounds} rounds, not "
                                         f"{run.budget} in {run.rounds}")
        if len(self.rounds) > run.rounds:
            raise OptionError(self.root, f"holds {len(self.rounds)} rounds, past the run's "
                                         f"budget of {run.rounds}")
        if owner != run:  # the same budget: a new run folder, or a store of no run yet
            self.index.run = run
            self._write_index()

    def check(self, dataset: UnifiedDataset, split: str | None = None,
              grid: SelectionGrid | None = None) -> None:
        """Refuse a store made for another dataset (or split, or selection ``grid``)."""
        index = self.index
        identity = self.identity(dataset, split or index.split)
        made_for = index.dataset
        if made_for != identity:
            changed = sorted(k for k in identity if made_for.get(k) != identity[k])
            raise OptionError(self.root, f"was made for another dataset ({', '.join(changed)} "
                                         f"differ: {made_for.get('source_path')}, split "
                                         f"{made_for.get('split')})")
        if grid is None:
            return
        if index.voxel_size != grid.voxel_size:
            raise OptionError(self.root, f"was made with voxel size {index.voxel_size}, not "
                                         f"{grid.voxel_size}")
        if index.rounding != grid.rounding:
            raise OptionError(self.root, f"was made with --select-rounding {index.rounding}, "
                                         f"not {grid.rounding}")
        if index.point_cap != grid.point_cap:
            raise OptionError(self.root, f"was made with --point-cap {index.point_cap}, not "
                                         f"{grid.point_cap}")

    @property
    def voxel_size(self) -> float:
        """The selection voxel size."""
        return float(self.index.voxel_size)

    @property
    def rounding(self) -> str:
        """How the selection grid rounds coordinates (see :data:`pcal.voxel.ROUNDINGS`)."""
        return self.index.rounding

    @property
    def point_cap(self) -> int | str:
        """Points a query covers per voxel: all, auto or a number (:func:`point_cap`)."""
        return self.index.point_cap

    @property
    def split(self) -> str:
        """The dataset split the store labels."""
        return self.index.split

    @property
    def rounds(self) -> list[Round]:
        """The committed rounds, oldest first."""
        return self.index.rounds

    @property
    def totals(self) -> dict:
        """Counts over the store's scans as of the last change (see :class:`Totals`)."""
        return self.index.totals

    def open_round(self) -> Round | None:
        """The last round if its queries are not all annotated yet."""
        if self.rounds and not self.rounds[-1].annotated:
            return self.rounds[-1]
        return None

    def commit_round(self, dataset: UnifiedDataset, entry: Round) -> Round:
        """Commit a round whose queries are saved: append it to the index, recount the
        totals (the round is annotated where no query is open) and write the index."""
        self.index.rounds.append(entry)
        totals = self.count(dataset)
        entry.annotated = totals.open_voxels == 0
        self.index.totals = totals.to_dict()
        self._write_index()
        return entry

    def begin_annotation(self) -> None:
        """Forget the totals before records change (so that a killed annotation leaves no
        stale totals: they are counted again when it is rerun); writes the index."""
        self.index.totals = {}
        self._write_index()

    def reopen_round(self) -> None:
        """Mark the last round open again (a query of it was reopened) and forget the totals;
        writes the index."""
        self.index.rounds[-1].annotated = False
        self.begin_annotation()

    def mark_annotated(self, totals: Totals) -> None:
        """Record annotation: the new totals and, where no query is open, every round as
        annotated; writes the index."""
        if totals.open_voxels == 0:
            for entry in self.index.rounds:
                entry.annotated = True
        self.index.totals = totals.to_dict()
        self._write_index()

    def count(self, dataset: UnifiedDataset) -> Totals:
        """The totals counted from the records (queries of the committed rounds)."""
        totals = Totals(dataset.manifest.class_names)
        for scan_id in dataset.scan_ids(self.split):
            points, _ = dataset.paths(scan_id)
            totals.add(self.load_scan(scan_id, kitti.read_points(points).shape[0]))
        return totals

    def scan_path(self, scan_id: str) -> Path:
        """``STORE/scans/SS/NNNNNN.npz``."""
        return self.root / "scans" / f"{scan_id}.npz"

    def load_scan(self, scan_id: str, num_points: int) -> ScanLabels:
        """One scan's record, without the queries of uncommitted rounds."""
        path = self.scan_path(scan_id)
        if not path.is_file():
            return ScanLabels.empty(scan_id, num_points)
        record = ScanLabels(scan_id, *_read_arrays(path, ("queries", "labels",
                                                          "labelled_round")))
        _check_record(path, record, num_points, len(self.index.dataset["classes"]))
        record.queries = self._committed(record.queries)
        stale = record.labelled_round > len(self.rounds)
        record.labels[stale], record.labelled_round[stale] = 0, 0
        return record

    def committed_queries(self, scan_id: str) -> np.ndarray:
        """One scan's query rows of the committed rounds, read without its labels (a scan
        with no record has none)."""
        path = self.scan_path(scan_id)
        if not path.is_file():
            return np.zeros((0, 5), np.int64)
        (queries,) = _read_arrays(path, ("queries",))
        _check_queries(path, queries)
        return self._committed(queries)

    def _committed(self, queries: np.ndarray) -> np.ndarray:
        """The rows of committed rounds (those the index lists)."""
        return queries[queries[:, 0] <= len(self.rounds)]

    def query_points(self, scan: Scan, open_only: bool = False) -> ScanQueries:
        """The scan's record and its queries (all, or only the open ones) located among its
        points on the store's grid."""
        record = self.load_scan(scan.scan_id, scan.num_points)
        rows = record.open_queries if open_only else record.queries
        if len(rows) == 0:
            return ScanQueries(record, rows, None, np.zeros(0, np.int64))
        voxels, kept = self.voxels_of(scan)
        return ScanQueries(record, rows, voxels, voxels_of_queries(voxels, rows), kept)

    def voxels_of(self, scan: Scan) -> tuple[VoxelMap, np.ndarray]:
        """The scan's voxels on the store's selection grid, and (N,) the points a query of
        them covers (each voxel's first points up to the store's point cap)."""
        voxels = voxelize(scan.points[:, :3], self.voxel_size, self.rounding)
        return voxels, first_points(voxels, point_cap(voxels, self.point_cap))

    def open_query_points(self, scan: Scan) -> ScanQueries:
        """:meth:`query_points` of the queries not annotated yet."""
        return self.query_points(scan, open_only=True)

    def save_scan(self, record: ScanLabels) -> None:
        """Write one scan's record atomically."""
        atomic_write_bytes(self.scan_path(record.scan_id), record.to_bytes())

    def _write_index(self) -> None:
        atomic_write_text(self.index_path, json.dumps(self.index.to_dict(), indent=2),
                          fsync=True)


def _check_counts(path: Path, totals: TotalsRecord, class_names: list[str]) -> None:
    """Raise :class:`ManifestError` unless the counts are finite and not negative, with a
    class count for ignored and each class of ``class_names``."""
    for key, value in asdict(totals).items():
        if key != "class_counts" and not 0 <= value < float("inf"):
            raise ManifestError(path, f"invalid label store totals: {key!r} is {value!r}")
    if list(totals.class_counts) != ["ignored", *class_names] or \
            min(totals.class_counts.values(), default=0) < 0:
        raise ManifestError(path, "invalid label store index: 'totals.class_counts' is not a "
                                  "count per class (ignored and each class of the dataset)")


def _read_arrays(path: Path, names: tuple[str, ...]) -> list[np.ndarray]:
    """The named arrays of a record's .npz; raises :class:`ManifestError` naming ``path``
    where it cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return [data[name] for name in names]
    except NUMPY_READ_ERRORS as e:
        raise ManifestError(path, f"unreadable label store record ({first_line(e)})") from None


def _check_queries(path: Path, queries: np.ndarray) -> None:
    """Raise :class:`ManifestError` unless ``queries`` is an integer (Q, 5) array of rounds
    1 or more, voxel keys that pcal can pack, 0/1 flags and no voxel queried twice."""
    if queries.dtype.kind not in "iu":
        raise ManifestError(path, "label store record holds non-integer arrays")
    if queries.ndim != 2 or queries.shape[1] != 5:
        raise ManifestError(path, f"queries have shape {queries.shape}, not (Q, 5)")
    if not len(queries):
        return
    queries = queries.astype(np.int64)
    if queries[:, 0].min() < 1:
        raise ManifestError(path, f"a query has round {queries[:, 0].min()} (rounds count "
                                  "from 1)")
    keys = queries[:, 1:4]
    if keys.min() < -COORD_LIMIT or keys.max() >= COORD_LIMIT:
        raise ManifestError(path, f"a query's voxel key lies beyond +-{COORD_LIMIT}")
    if not np.isin(queries[:, 4], (0, 1)).all():
        raise ManifestError(path, "a query's annotated flag is not 0 or 1")
    if len(np.unique(keys, axis=0)) < len(keys):
        raise ManifestError(path, "a voxel is queried twice")


def _check_record(path: Path, record: ScanLabels, num_points: int, num_classes: int) -> None:
    """Raise :class:`ManifestError` unless the record's arrays have the shapes, types and
    values of one for a scan of ``num_points`` in a task of ``num_classes``."""
    arrays = {"labels": record.labels, "labelled_round": record.labelled_round}
    if any(a.dtype.kind not in "iu" for a in arrays.values()):
        raise ManifestError(path, "label store record holds non-integer arrays")
    _check_queries(path, record.queries)
    for name in arrays:
        if arrays[name].shape != (num_points,):
            raise ManifestError(path, f"has {name} of shape {arrays[name].shape}, the scan "
                                      f"{num_points} points")
    if record.labels.max(initial=0) > num_classes:
        raise ManifestError(path, f"holds label {record.labels.max()} outside the task's "
                                  f"0..{num_classes}")
    if np.any((record.labels != 0) & (record.labelled_round == 0)):
        raise ManifestError(path, "holds labels on points it records as unlabelled")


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
        return asdict(TotalsRecord(
            self.scans, self.points, self.labelled_points,
            self.labelled_points / self.points if self.points else 0.0,
            self.annotated_voxels, self.open_voxels,
            self.annotated_voxels / self.scans if self.scans else 0.0,
            self.voxels_per_scan_max,
            {n: int(c) for n, c in zip(["ignored", *self.class_names], counts)}))
