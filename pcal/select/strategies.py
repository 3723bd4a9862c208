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

from pcal.voxel import VoxelMap

REDUCTIONS = ("max", "mean")


def point_entropy(probs: np.ndarray) -> np.ndarray:
    """-sum_k p_k log p_k per row, with 0 log 0 = 0 (never NaN for underflowed zeros).

    Examples
    --------
    >>> [round(float(h), 4) for h in point_entropy(np.array([[1.0, 0.0], [0.5, 0.5]]))]
    [0.0, 0.6931]
    """
    import torch  # late: listing STRATEGIES (pcal --help) needs no torch

    p = torch.from_numpy(np.ascontiguousarray(probs, dtype=np.float32))
    ones = torch.ones(p.shape[1])
    p_log_p = torch.log(p).mul_(p)
    entropy = torch.mv(p_log_p, ones)
    zeros = torch.isnan(entropy)  # rows with a p = 0: 0 * log 0 = NaN; recompute those only
    if zeros.any():
        rows = p[zeros]
        entropy[zeros] = torch.mv(torch.log(rows.clamp(min=np.finfo(np.float32).tiny)) * rows,
                                  ones)
    return 0.0 - entropy.numpy()  # 0 - x: no -0.0


def class_major(probs: np.ndarray, block: int = 4096) -> np.ndarray:
    """(N, C) -> contiguous (C, N) float32, copied in cache-sized blocks.

    Reductions over the C classes of one point are slow in the (N, C) layout (a short inner
    axis); in (C, N) they are C long vector operations.
    """
    out = np.empty((probs.shape[1], len(probs)), dtype=np.float32)
    for start in range(0, len(probs), block):
        out[:, start:start + block] = probs[start:start + block].T
    return out


def point_margin(probs: np.ndarray) -> np.ndarray:
    """top1 - top2 probability per row (one pass over the classes, keeping the top two)."""
    columns = class_major(probs)
    top1 = columns[0].copy()
    top2 = np.zeros_like(top1) if len(columns) > 1 else np.full_like(top1, -1.0)
    scratch = np.empty_like(top1)
    for column in columns[1:]:
        np.minimum(column, top1, out=scratch)
        np.maximum(top2, scratch, out=top2)
        np.maximum(top1, column, out=top1)
    return top1 - top2


def predicted_class(probs: np.ndarray) -> np.ndarray:
    """``argmax`` per row (the first of equal maxima), in the class-major layout."""
    columns = class_major(probs)
    if len(columns) > 255:
        return probs.argmax(axis=1)
    is_max = np.equal(columns, columns.max(axis=0)).view(np.uint8)
    is_max *= np.arange(len(columns), 0, -1, dtype=np.uint8)[:, None]  # earlier class: larger
    return len(columns) - is_max.max(axis=0).astype(np.int64)


def reduce_per_voxel(values: np.ndarray, voxels: VoxelMap, reduce: str) -> np.ndarray:
    """Per-voxel ``max`` or ``mean`` of per-point ``values``."""
    if reduce == "mean":
        return np.bincount(voxels.inverse, weights=values, minlength=voxels.num_voxels) \
            / voxels.counts
    if reduce == "max":
        import torch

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
    predicted = predicted_class(probs)
    histogram = np.bincount(voxels.inverse * num_classes + predicted,
                            minlength=voxels.num_voxels * num_classes)
    cells = np.flatnonzero(histogram)  # (voxel, class) pairs with points: n_k > 0 only
    voxel = cells // num_classes
    share = histogram[cells] / voxels.counts[voxel]
    return 0.0 - np.bincount(voxel, weights=share * np.log(share), minlength=voxels.num_voxels)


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
#: Strategies that reduce point scores per voxel (``--reduce``); the others ignore it.
REDUCES = frozenset({"entropy", "margin"})


def strategy_label(strategy: str, reduce: str) -> str:
    """``entropy (max)``, or ``vcd`` for a strategy that ignores the reduction."""
    return f"{strategy} ({reduce})" if strategy in REDUCES else strategy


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
    values = scores[index]
    if k < len(index):  # only the k best and their ties need ordering
        threshold = np.partition(values, len(values) - k)[len(values) - k]
        keep = values >= threshold
        index, values = index[keep], values[keep]
    tie_break = rng.permutation(len(index))
    order = np.lexsort((tie_break, -values))
    return index[order[:k]]
