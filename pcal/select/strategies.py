"""Scoring strategies: per-point probabilities -> one score per selection voxel.

Each strategy is a pure function ``(voxels, probs, labelled, rng, reduce) -> scores (V,)``
where a higher score is selected first. Point scores are reduced per voxel by ``max`` (the
paper) or ``mean``; NaN handling lives in :func:`point_entropy` (0 log 0 = 0).

- ``random``: uniform, so the seeded order picks among unlabelled voxels.
- ``entropy``: reduce over points of -sum_k p_k log p_k.
- ``margin``: reduce over points of (top1 - top2); the lowest wins (the score is negated).
- ``vcd``: the entropy of the voxel's histogram of predicted (argmax) classes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from pcal.voxel import VoxelMap

REDUCTIONS = ("max", "mean")


def point_entropy(probs: np.ndarray) -> np.ndarray:
    """-sum_k p_k log p_k per row, with 0 log 0 = 0 (never NaN for underflowed zeros).

    Examples
    --------
    >>> [round(float(h), 4) for h in point_entropy(np.array([[1.0, 0.0], [0.5, 0.5]]))]
    [0.0, 0.6931]
    """
    p = torch.from_numpy(np.ascontiguousarray(probs, dtype=np.float32))
    logs = torch.log(p.clamp(min=np.finfo(np.float32).tiny))
    logs.mul_(p)
    return 0.0 - torch.mv(logs, torch.ones(p.shape[1])).numpy()  # 0 - x: no -0.0


def point_margin(probs: np.ndarray) -> np.ndarray:
    """top1 - top2 probability per row."""
    p = torch.from_numpy(np.ascontiguousarray(probs, dtype=np.float32))
    if p.shape[1] < 2:
        return np.ones(len(p), dtype=np.float32)
    top = torch.topk(p, 2, dim=1).values
    return (top[:, 0] - top[:, 1]).numpy()


def reduce_per_voxel(values: np.ndarray, voxels: VoxelMap, reduce: str) -> np.ndarray:
    """Per-voxel ``max`` or ``mean`` of per-point ``values``."""
    if reduce == "mean":
        return np.bincount(voxels.inverse, weights=values, minlength=voxels.num_voxels) \
            / voxels.counts
    if reduce == "max":
        out = torch.full((voxels.num_voxels,), -torch.inf, dtype=torch.float64)
        out.scatter_reduce_(0, torch.from_numpy(voxels.inverse),
                            torch.from_numpy(np.asarray(values, dtype=np.float64)), "amax")
        return out.numpy()
    raise ValueError(f"unknown reduction {reduce!r} (choose from {', '.join(REDUCTIONS)})")


def random_scores(voxels: VoxelMap, probs, labelled, rng: np.random.Generator,
                  reduce: str = "max") -> np.ndarray:
    """Uniform random scores."""
    return rng.random(voxels.num_voxels)


def entropy_scores(voxels: VoxelMap, probs: np.ndarray, labelled, rng,
                   reduce: str = "max") -> np.ndarray:
    """Reduced per-point entropy."""
    return reduce_per_voxel(point_entropy(probs), voxels, reduce)


def margin_scores(voxels: VoxelMap, probs: np.ndarray, labelled, rng,
                  reduce: str = "max") -> np.ndarray:
    """Minus the reduced per-point margin (the lowest margin wins)."""
    return -reduce_per_voxel(point_margin(probs), voxels, reduce)


def vcd_scores(voxels: VoxelMap, probs: np.ndarray, labelled, rng,
               reduce: str = "max") -> np.ndarray:
    """Voxel confusion degree: -sum_k (n_k / n) log(n_k / n) over predicted classes k.

    Examples
    --------
    >>> from pcal.voxel import voxelize
    >>> vm = voxelize(np.array([[0.1, 0, 0], [0.2, 0, 0], [1.1, 0, 0], [1.2, 0, 0]]), 1.0)
    >>> probs = np.array([[0.9, 0.1], [0.8, 0.2], [0.9, 0.1], [0.2, 0.8]])
    >>> vcd_scores(vm, probs, None, None).round(4).tolist()  # one class; two in equal numbers
    [0.0, 0.6931]
    """
    num_classes = probs.shape[1]
    predicted = torch.from_numpy(np.ascontiguousarray(probs, dtype=np.float32)).argmax(1).numpy()
    histogram = np.bincount(voxels.inverse * num_classes + predicted,
                            minlength=voxels.num_voxels * num_classes)
    share = histogram.reshape(voxels.num_voxels, num_classes) / voxels.counts[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(share > 0, share * np.log(share), 0.0)
    return 0.0 - terms.sum(axis=1)


Strategy = Callable[..., np.ndarray]

#: Strategies by name: a new strategy is one function and one line here.
STRATEGIES: dict[str, Strategy] = {
    "random": random_scores,
    "entropy": entropy_scores,
    "margin": margin_scores,
    "vcd": vcd_scores,
}

#: Strategies that need no model output.
NEEDS_NO_PROBS = frozenset({"random"})


def select_top_k(scores: np.ndarray, candidates: np.ndarray, k: int,
                 rng: np.random.Generator) -> np.ndarray:
    """Indices of the ``k`` best-scoring candidate voxels; ties broken by a seeded order.

    Examples
    --------
    >>> select_top_k(np.array([0.5, 0.9, 0.9, 0.1]), np.array([True, True, False, True]), 2,
    ...              np.random.default_rng(0)).tolist()
    [1, 0]
    """
    index = np.flatnonzero(candidates)
    if len(index) == 0 or k <= 0:
        return np.zeros(0, dtype=np.int64)
    tie_break = rng.permutation(len(index))
    order = np.lexsort((tie_break, -scores[index]))
    return index[order[:k]]
