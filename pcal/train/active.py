"""The selection step of the active settings, run between epochs by the training loop."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path

from pcal.datasets.unified import UnifiedDataset
from pcal.select.export import export_queries
from pcal.select.rounds import (
    annotate_round,
    check_selection,
    open_store,
    oracle,
    round_entry,
    select_scans,
)
from pcal.select.store import LabelStore
from pcal.select.strategies import NEEDS_NO_PROBS
from pcal.train.config import TrainConfig
from pcal.train.distributed import ALONE, Ranks
from pcal.train.predictor import Predictor

STORE_NAME = "labels"


@dataclass(frozen=True)
class Paused:
    """A run stopped so that a person can label round ``round``'s queries in ``queries``."""

    round: int
    queries: Path


def label_store(cfg: TrainConfig) -> LabelStore:
    """The run's label store, ``RUN_DIR/labels``."""
    return LabelStore(Path(cfg.out) / STORE_NAME)


def selection_step(cfg: TrainConfig, epoch: int, predictor: Predictor, data: UnifiedDataset,
                   store: LabelStore, ranks: Ranks = ALONE) -> dict | Paused | None:
    """Select and annotate the round due before ``epoch`` in ``store``; None where no round
    is due.

    Idempotent, so a resumed run repeats nothing: a round already committed is not selected
    again, and only its open queries are annotated. With several processes the scans are
    shared out for selection (each scan's choice depends only on seed, round and scan, so the
    queries are those of one process) and rank 0 commits and annotates; every rank then reads
    the index again. With ``pause_for_annotation`` the open queries are exported and
    :class:`Paused` returned.
    """
    round_ = cfg.round_at(epoch)
    if round_ is None:
        return None
    with store.locked() if ranks.main else contextlib.nullcontext():
        return _select_and_annotate(cfg, round_, predictor, data, store, ranks)


def _select_and_annotate(cfg: TrainConfig, round_: int, predictor: Predictor,
                         data: UnifiedDataset, store: LabelStore, ranks: Ranks) -> dict | Paused:
    if not store.exists() or len(store.rounds) < round_:
        probabilities = None if cfg.strategy in NEEDS_NO_PROBS else predictor.probabilities
        per_round = cfg.voxels_in_round(round_)
        check_selection(cfg.strategy, cfg.reduce, per_round, probabilities,
                        cfg.select_voxel_size, cfg.select_rounding)
        if ranks.main:
            open_store(data, store, "train", cfg.select_voxel_size, cfg.select_rounding)
        ranks.barrier()
        store.reload()
        start = time.perf_counter()
        counts = select_scans(data, store, round_, ranks.shard(data.scan_ids("train")),
                              cfg.strategy, probabilities, per_round, cfg.reduce, cfg.seed)
        queried, points = (int(v) for v in ranks.total(list(counts)))
        ranks.barrier()
        if ranks.main:
            store.commit_round(data, round_entry(round_, cfg.strategy, per_round, cfg.reduce,
                                                 cfg.seed, queried, points, start))
        ranks.barrier()
        store.reload()
    if store.open_round() is not None:
        if cfg.pause_for_annotation:
            queries = Path(cfg.out) / "queries" / f"round_{round_}"
            if ranks.main:
                export_queries(data, store, queries)
            ranks.barrier()
            return Paused(round_, queries)
        if ranks.main:
            annotate_round(data, store, oracle)
        ranks.barrier()
        store.reload()
    entry = store.rounds[round_ - 1]
    return {"round": round_, "strategy": entry.strategy,
            "queried_voxels": entry.queried_voxels, **store.totals}
