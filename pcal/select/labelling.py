"""A person labelling the open round of a label store, one queried voxel at a time.

The browser page (:mod:`pcal.serve.page`) is a view of a :class:`LabellingSession`: it shows
the session's scans and voxels and turns key presses into the session's edits. Every edit that
completes a voxel is written to the store at once, as ``annotate --import`` writes it (the
scan's record atomically, only the query's points, ids of the task); while labelling goes on
the index's totals are unknown (``{}``) and they are counted again when the round is done or
the session closes. The caller holds the store's lock for the session's life.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pcal.datasets.scan import Scan
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.select.store import LabelStore

#: A point of a voxel no one has labelled yet (and no model pre-filled).
UNLABELLED = -1
#: Scans kept loaded (points, grid, predictions) while a person moves between them.
CACHED_SCANS = 4


@dataclass
class VoxelQuery:
    """One queried voxel: its query (round, key), the points it covers (indices into the
    scan), its bounds in metres, the labels shown (one per point; :data:`UNLABELLED` where none
    yet) and whether they are saved in the store."""

    round: int
    key: np.ndarray
    points: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    labels: np.ndarray
    saved: bool = False
    #: Counts the changes of ``labels`` or ``saved``: an edit made on an older one is refused.
    version: int = 0

    @property
    def center(self) -> np.ndarray:
        """The voxel's centre, in metres."""
        return (self.lower + self.upper) / 2

    @property
    def complete(self) -> bool:
        """Whether every point has a label."""
        return bool(np.all(self.labels != UNLABELLED))


@dataclass
class ScanWork:
    """A scan being labelled: its points, its queried voxels of the open round and the
    model's predicted ids (1..C per point) where a model pre-fills."""

    scan: Scan
    voxels: list[VoxelQuery]
    predicted: np.ndarray | None = None


@dataclass
class Edit:
    """What one action of tab ``editor`` changed, for its undo: a voxel's labels and saved
    state before it, and the voxel's version the action left."""

    editor: int
    scan_id: str
    voxel: int
    labels: np.ndarray
    saved: bool
    version: int = 0


class StaleEditError(OptionError):
    """An edit made on a view of a voxel that another tab has changed since."""


@dataclass
class Progress:
    """Voxels saved and queried per scan of the open round."""

    saved: dict[str, int] = field(default_factory=dict)
    queried: dict[str, int] = field(default_factory=dict)

    @property
    def total_saved(self) -> int:
        """Voxels saved over all scans."""
        return sum(self.saved.values())

    @property
    def total_queried(self) -> int:
        """Voxels queried over all scans."""
        return sum(self.queried.values())


class LabellingSession:
    """The open round of ``store`` (whose lock the caller holds) on ``dataset``, labelled by
    a person; ``predict`` (scan -> (N,) ids 1..C) pre-fills each voxel's labels.

    Raises :class:`OptionError` naming the store where it has no open round.
    """

    def __init__(self, dataset: UnifiedDataset, store: LabelStore,
                 predict: Callable[[Scan], np.ndarray] | None = None) -> None:
        store.check(dataset)
        open_round = store.open_round()
        if open_round is None:
            raise OptionError(store.root, "has no open queries to label (run pcal select, or "
                                          "pcal train --pause-for-annotation, first)")
        self.dataset = dataset
        self.store = store
        self.round = open_round.round
        self.predict = predict
        self.class_names = dataset.manifest.class_names
        self.progress = Progress()
        for scan_id in dataset.scan_ids(store.split):
            rows = store.committed_queries(scan_id)
            rows = rows[rows[:, 0] == self.round]
            if len(rows):
                self.progress.queried[scan_id] = len(rows)
                self.progress.saved[scan_id] = int((rows[:, 4] == 1).sum())
        self.scan_ids = list(self.progress.queried)
        self._loaded: OrderedDict[str, ScanWork] = OrderedDict()
        self._undo: list[Edit] = []
        self._versions: dict[tuple[str, tuple[int, ...]], int] = {}
        self._writing = False
        if self.done:  # every record answered, the index not told (a server killed at the end)
            store.mark_annotated(store.count(dataset))

    @property
    def done(self) -> bool:
        """Whether every voxel of the round is saved."""
        return self.progress.total_saved == self.progress.total_queried

    def work(self, scan_id: str) -> ScanWork:
        """The scan with its queried voxels (loaded on first use, a few kept)."""
        if scan_id in self._loaded:
            self._loaded.move_to_end(scan_id)
            return self._loaded[scan_id]
        if scan_id not in self.progress.queried:
            raise OptionError("--store", f"scan {scan_id} has no queries in round {self.round}")
        scan = self.dataset.load(scan_id, with_labels=False)
        predicted = self.predict(scan) if self.predict is not None else None
        queries = self.store.query_points(scan)
        lower, upper = queries.bounds()
        voxels = []
        for q, row in enumerate(queries.rows):
            if row[0] != self.round:
                continue
            points = queries.points(q)
            saved = bool(row[4])
            if saved:
                labels = queries.record.labels[points].astype(np.int64)
            elif predicted is not None:
                labels = predicted[points].astype(np.int64)
            else:
                labels = np.full(len(points), UNLABELLED, np.int64)
            version = self._versions.get((scan_id, tuple(row[1:4].tolist())), 0)
            voxels.append(VoxelQuery(int(row[0]), row[1:4].copy(), points, lower[q], upper[q],
                                     labels, saved, version))
        self._loaded[scan_id] = ScanWork(scan, voxels, predicted)
        while len(self._loaded) > CACHED_SCANS:
            self._loaded.popitem(last=False)
        return self._loaded[scan_id]

    def voxel(self, scan_id: str, voxel: int) -> VoxelQuery:
        """Voxel ``voxel`` of scan ``scan_id``; raises :class:`OptionError` for a scan or voxel
        the round does not have (a value a browser made up)."""
        if not isinstance(voxel, int) or isinstance(voxel, bool):
            raise OptionError("voxel", f"{voxel!r} is not a voxel number")
        voxels = self.work(scan_id).voxels
        if not 0 <= voxel < len(voxels):
            raise OptionError("voxel", f"scan {scan_id} has voxels 1..{len(voxels)} in round "
                                       f"{self.round}, not {voxel + 1}")
        return voxels[voxel]

    def label(self, scan_id: str, voxel: int, class_id: int,
              points: np.ndarray | None = None, save: bool = False, editor: int = 0,
              seen: int | None = None) -> None:
        """Give ``class_id`` (1..C, or 0: ignored, e.g. noise) to ``points`` (a mask over the
        voxel's points; all where None) of voxel ``voxel``, for tab ``editor``, which last
        saw the voxel at version ``seen`` (None: unchecked). The voxel is then written to the
        store with ``save``, and always where it was saved already (one undo step)."""
        if not 0 <= class_id <= len(self.class_names):
            raise OptionError("class", f"{class_id} is not a class of the task "
                                       f"(0..{len(self.class_names)})")
        query = self._editable(scan_id, voxel, seen)
        if points is not None and (points.dtype != bool or points.shape != query.labels.shape):
            raise OptionError("selection", f"does not cover the voxel's {len(query.labels)} "
                                           "points")
        edit = self._remember(editor, scan_id, voxel, query)
        query.labels[slice(None) if points is None else points] = class_id
        self._bump(scan_id, query)
        if save or query.saved:
            self._write(scan_id, query, saved=True)
        edit.version = query.version

    def save(self, scan_id: str, voxel: int, editor: int = 0, seen: int | None = None) -> None:
        """Write voxel ``voxel`` as shown to the store (accepting pre-filled labels); raises
        :class:`OptionError` while a point has no label, :class:`StaleEditError` where the voxel
        changed after version ``seen``."""
        query = self._editable(scan_id, voxel, seen)
        if not query.complete:
            missing = int((query.labels == UNLABELLED).sum())
            raise OptionError("voxel", f"{missing} of its {len(query.labels)} points have no "
                                       "label yet")
        edit = self._remember(editor, scan_id, voxel, query)
        self._write(scan_id, query, saved=True)
        edit.version = query.version

    def undo(self, editor: int = 0) -> tuple[str, int] | None:
        """Take back tab ``editor``'s last edit (reopening a voxel in the store where the
        edit saved it); returns the scan and voxel it touched, None where the tab has nothing
        to undo. Raises :class:`StaleEditError` where another tab changed the voxel since."""
        index = next((i for i in range(len(self._undo) - 1, -1, -1)
                      if self._undo[i].editor == editor), None)
        if index is None:
            return None
        edit = self._undo.pop(index)
        query = self.voxel(edit.scan_id, edit.voxel)
        if query.version != edit.version:
            raise StaleEditError("undo", f"voxel {edit.voxel + 1} of scan {edit.scan_id} was "
                                         "changed in another tab after your edit; its labels "
                                         "now are shown")
        was_saved = query.saved
        query.labels[:] = edit.labels
        self._bump(edit.scan_id, query)
        if edit.saved or was_saved:
            self._write(edit.scan_id, query, saved=edit.saved)
        return edit.scan_id, edit.voxel

    def _bump(self, scan_id: str, query: VoxelQuery) -> None:
        """Count a change of the voxel (kept past the scan's eviction from the cache)."""
        query.version += 1
        self._versions[scan_id, tuple(query.key.tolist())] = query.version

    def _editable(self, scan_id: str, voxel: int, seen: int | None) -> VoxelQuery:
        query = self.voxel(scan_id, voxel)
        if seen is not None and query.version != seen:
            raise StaleEditError("voxel", f"voxel {voxel + 1} of scan {scan_id} was changed in "
                                     "another tab; its labels now are shown (press the key "
                                     "again to change them)")
        return query

    def close(self) -> None:
        """Count the store's totals again if anything was written (they are unknown while
        labelling goes on)."""
        if self._writing:
            self.store.mark_annotated(self.store.count(self.dataset))
            self._writing = False

    def _remember(self, editor: int, scan_id: str, voxel: int, query: VoxelQuery) -> Edit:
        """Record voxel ``voxel`` (``query``) as it is before ``editor``'s edit; the edit sets
        the version it leaves."""
        edit = Edit(editor, scan_id, voxel, query.labels.copy(), query.saved)
        self._undo.append(edit)
        return edit

    def _write(self, scan_id: str, query: VoxelQuery, saved: bool) -> None:
        """Write the scan's record with ``query`` answered (``saved``) or open again."""
        scan = self.work(scan_id).scan
        record = self.store.load_scan(scan_id, scan.num_points)
        if saved:
            record.annotate(query.round, query.key, query.points, query.labels.astype(np.uint16))
        else:
            record.reopen(query.round, query.key, query.points)
        if self.done and not saved:  # the round was annotated: open again, totals unknown
            self.store.reopen_round()
        elif not self._writing:  # the totals are unknown until close()
            self.store.begin_annotation()
        self._writing = True
        self.store.save_scan(record)
        self.progress.saved[scan_id] += int(saved) - int(query.saved)
        query.saved = saved
        self._bump(scan_id, query)
        if self.done:
            self.close()
