"""The selection step of the active settings: between epochs (eval mode), or inside the
selection epoch's training steps (online mode)."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pcal.datasets.unified import UnifiedDataset
from pcal.select.export import export_queries
from pcal.select.rounds import (
    annotate_round,
    answer_queries,
    open_store,
    oracle,
    round_entry,
    select_scan,
    select_scans,
)
from pcal.select.store import LabelStore, Round, RunBudget
from pcal.train.config import TrainConfig
from pcal.train.data import Batch
from pcal.train.distributed import ALONE, Ranks
from pcal.train.predictor import Predictor, class_logits

STORE_NAME = "labels"


@dataclass(frozen=True)
class Paused:
    """A run stopped so that a person can label round ``round``'s queries in ``queries``."""

    round: int
    queries: Path


def label_store(cfg: TrainConfig) -> LabelStore:
    """The run's label store, ``RUN_DIR/labels``."""
    return LabelStore(Path(cfg.out) / STORE_NAME)


def run_budget(cfg: TrainConfig) -> RunBudget:
    """What the run's store records of the run: its folder (real path) and budget."""
    return RunBudget(str(Path(cfg.out).resolve()), cfg.selection.budget, cfg.rounds)


def check_run_store(cfg: TrainConfig, data: UnifiedDataset, store: LabelStore) -> None:
    """Refuse to resume with a store made for another dataset, selection grid or budget."""
    if store.exists():
        store.check(data, "train", cfg.selection.grid)
        store.check_owner(run_budget(cfg))


@dataclass(frozen=True)
class SelectionStep:
    """What the selection step before an epoch did: nothing (no round due), a round labelled
    (``stats`` for the epoch's metrics line), a pause for a person (``paused``), or a round
    left for the epoch's training steps to select (``online``)."""

    stats: dict | None = None
    paused: Paused | None = None
    online: OnlineRound | None = None


def selection_step(cfg: TrainConfig, epoch: int, predictor: Predictor, data: UnifiedDataset,
                   store: LabelStore, ranks: Ranks = ALONE) -> SelectionStep:
    """Select and annotate the round due before ``epoch`` in ``store`` (nothing where no
    round is due).

    Idempotent, so a resumed run repeats nothing: a round already committed is not selected
    again, and only its open queries are annotated. With several processes the scans are
    shared out for selection (each scan's choice depends only on seed, round and scan, so the
    queries are those of one process) and rank 0 commits and annotates; every rank then reads
    the index again. With ``pause_for_annotation`` the open queries are exported and the step
    is ``paused``. In the ``online`` mode a round not selected yet is left to the epoch's
    training steps (``online``).
    """
    round_ = cfg.round_at(epoch)
    if round_ is None:
        return SelectionStep()
    s = cfg.selection
    with store.locked() if ranks.main else contextlib.nullcontext():
        if not store.exists() or len(store.rounds) < round_:
            if ranks.main:
                open_store(data, store, "train", s.grid, run_budget(cfg))
            ranks.barrier()
            store.reload()
            if s.mode == "online":
                return SelectionStep(online=OnlineRound(cfg, round_, data, store, ranks))
            _select(cfg, round_, predictor, data, store, ranks)
        return _annotate(cfg, round_, data, store, ranks)


def _select(cfg: TrainConfig, round_: int, predictor: Predictor, data: UnifiedDataset,
            store: LabelStore, ranks: Ranks) -> None:
    options = cfg.selection.round_options(round_, cfg.seed)
    probabilities = None if options.needs_no_model else predictor.probabilities
    start = time.perf_counter()
    counts = select_scans(data, store, round_, ranks.shard(data.scan_ids("train")), options,
                          probabilities)
    queried, points = (int(v) for v in ranks.total(list(counts)))
    ranks.barrier()
    if ranks.main:
        store.commit_round(data, round_entry(round_, options, queried, points, start))
    ranks.barrier()
    store.reload()


def _annotate(cfg: TrainConfig, round_: int, data: UnifiedDataset, store: LabelStore,
              ranks: Ranks) -> SelectionStep:
    if store.open_round() is not None:
        if cfg.selection.pause_for_annotation:
            queries = Path(cfg.out) / "queries" / f"round_{round_}"
            if ranks.main:
                export_queries(data, store, queries)
            ranks.barrier()
            return SelectionStep(paused=Paused(round_, queries))
        if ranks.main:
            annotate_round(data, store, oracle)
        ranks.barrier()
        store.reload()
    return SelectionStep(stats=round_stats(store, round_))


def round_stats(store: LabelStore, round_: int) -> dict:
    """What the metrics line says of round ``round_``: its strategy, voxels and the totals."""
    entry = store.rounds[round_ - 1]
    return {"round": round_, "strategy": entry.strategy, "reduce": entry.reduce,
            "mode": entry.mode,
            "queried_voxels": entry.queried_voxels, **store.totals}


class OnlineRound:
    """A round selected inside its epoch's training steps, as the official code: each scan
    is scored from its own forward pass of the step (train mode, augmented), mapped back to
    its raw points, and labelled by the oracle at once, so that the step's loss has them.

    Every scan is selected once, by the process that visits it first in the epoch's seeded
    order (:meth:`select` skips the others). Its record is saved at once but the round counts
    only when :meth:`commit` writes the index after the epoch, so a run killed in the epoch
    replays it from ``last.pt`` and selects the same voxels again.
    """

    def __init__(self, cfg: TrainConfig, round_: int, data: UnifiedDataset, store: LabelStore,
                 ranks: Ranks) -> None:
        self.cfg, self.round, self.data, self.store, self.ranks = cfg, round_, data, store, ranks
        self.owned: set[str] = set()
        self.queried = [0, 0, 0.0]  # voxels, points, seconds

    def select(self, batch: Batch, logits: torch.Tensor) -> None:
        """Select and label the batch's scans (of ``self.owned``) from the step's ``logits``;
        their rows of ``batch.labels`` become the labels with the new ones."""
        options = self.cfg.selection.round_options(self.round, self.cfg.seed)
        start = time.perf_counter()
        num_classes = self.data.manifest.num_classes
        for b, scan_id in enumerate(batch.scan_ids):
            if scan_id not in self.owned:
                continue
            self.owned.discard(scan_id)
            rows = slice(batch.point_offsets[b], batch.point_offsets[b + 1])
            scan = self.data.load(scan_id)
            probs = None
            if not options.needs_no_model:
                probs = torch.softmax(class_logits(logits[rows], num_classes), 1).cpu().numpy()
            queries, points = select_scan(self.store, scan, self.data, self.round, options,
                                          probs)
            answer_queries(queries, oracle(scan, queries.record, queries.mask))
            self.store.save_scan(queries.record)
            batch.labels[rows] = torch.from_numpy(queries.record.labels.astype(np.int64))
            self.queried[0] += len(queries)
            self.queried[1] += points
        self.queried[2] += time.perf_counter() - start

    def commit(self) -> dict:
        """After the epoch: record the round in the store's index (rank 0); its stats."""
        voxels, points, seconds = self.ranks.total(self.queried)
        self.ranks.barrier()
        if self.ranks.main:
            o = self.cfg.selection.round_options(self.round, self.cfg.seed)
            with self.store.locked():
                self.store.commit_round(self.data, Round(
                    self.round, o.strategy, o.per_round, o.reduce, o.seed, int(voxels),
                    int(points), seconds=round(seconds, 3), mode="online"))
        self.ranks.barrier()
        self.store.reload()
        return round_stats(self.store, self.round)
