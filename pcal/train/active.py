"""The selection step of the active settings, run between epochs by the training loop."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from pcal.datasets.unified import UnifiedDataset
from pcal.select.export import export_queries
from pcal.select.rounds import annotate_round, oracle, probabilities_from_model, select_round
from pcal.select.store import LabelStore
from pcal.select.strategies import NEEDS_NO_PROBS
from pcal.train.config import TrainConfig

STORE_NAME = "labels"


@dataclass(frozen=True)
class Paused:
    """A run stopped so that a person can label round ``round``'s queries in ``queries``."""

    round: int
    queries: Path


def label_store(cfg: TrainConfig) -> LabelStore:
    """The run's label store, ``RUN_DIR/labels``."""
    return LabelStore(Path(cfg.out) / STORE_NAME)


def selection_step(cfg: TrainConfig, epoch: int, model: torch.nn.Module,
                   data: UnifiedDataset, device: torch.device) -> dict | Paused | None:
    """Select and annotate the round due before ``epoch``; None where no round is due.

    Idempotent, so a resumed run repeats nothing: a round already committed is not selected
    again, and only its open queries are annotated. With ``pause_for_annotation`` the open
    queries are exported and :class:`Paused` returned instead.
    """
    round_ = cfg.round_at(epoch)
    if round_ is None:
        return None
    store = label_store(cfg)
    if not store.exists() or len(store.rounds) < round_:
        probabilities = None
        if cfg.strategy not in NEEDS_NO_PROBS:
            model.eval()
            probabilities = probabilities_from_model(model, cfg.voxel_size, device)
        select_round(data, store, cfg.strategy, probabilities,
                     per_round=cfg.voxels_in_round(round_), voxel_size=cfg.select_voxel_size,
                     reduce=cfg.reduce, split="train", seed=cfg.seed)
        store = label_store(cfg)
    if store.open_round() is not None:
        if cfg.pause_for_annotation:
            queries = Path(cfg.out) / "queries" / f"round_{round_}"
            export_queries(data, store, queries)
            return Paused(round_, queries)
        annotate_round(data, store, oracle)
        store = label_store(cfg)
    entry = store.rounds[round_ - 1]
    return {"round": round_, "strategy": entry["strategy"],
            "queried_voxels": entry["queried_voxels"], **store.index["totals"]}
