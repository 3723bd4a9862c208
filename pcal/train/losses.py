"""Losses on labelled points: cross-entropy and the Lovász-softmax (Berman et al., CVPR 2018)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

IGNORE = -1  # target of unlabelled / ignored points (unified id 0)


def _lovasz_gradient(ground_truth_sorted: torch.Tensor) -> torch.Tensor:
    """Gradient of the Lovász extension of the Jaccard loss w.r.t. sorted errors."""
    gts = ground_truth_sorted.sum()
    intersection = gts - ground_truth_sorted.cumsum(0)
    union = gts + (1 - ground_truth_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    jaccard[1:] = jaccard[1:] - jaccard[:-1]
    return jaccard


def lovasz_softmax(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Lovász-softmax over the classes present in ``target`` (IGNORE points left out)."""
    keep = target != IGNORE
    probs, target = F.softmax(logits[keep].float(), dim=1), target[keep]
    losses = []
    for c in torch.unique(target):
        foreground = (target == c).float()
        errors = (foreground - probs[:, c]).abs()
        errors_sorted, perm = torch.sort(errors, descending=True)
        losses.append(torch.dot(errors_sorted, _lovasz_gradient(foreground[perm])))
    return torch.stack(losses).mean() if losses else logits.sum() * 0.0


def class_weights(target: torch.Tensor, columns: int, epsilon: float = 0.001) -> torch.Tensor:
    """SalsaNext's class weights, 1 / (share + ``epsilon``), from the shares of the labelled
    points of ``target`` (IGNORE left out) among ``columns`` classes.

    >>> [round(w, 2) for w in class_weights(torch.tensor([0, 0, 0, 1, IGNORE]), 3).tolist()]
    [1.33, 3.98, 1000.0]
    """
    counts = torch.bincount(target[target != IGNORE], minlength=columns).float()
    return 1 / (counts / counts.sum().clamp_min(1) + epsilon)


def segmentation_loss(logits: torch.Tensor, labels: torch.Tensor, kind: str = "ce",
                      label_smoothing: float = 0.0, class_zero: bool = False) -> torch.Tensor:
    """Loss of ``logits`` (P, C) against unified ``labels`` (P,) with 0 = ignored.

    ``kind`` is "ce" or "ce+lovasz" (weights 1 and 1, as the official code), or
    "wce+lovasz" (SalsaNext's: the cross-entropy weighted per class by 1 / (share + 0.001),
    the shares those of the labelled points in the batch, since an active run knows no
    others); the cross-entropy's targets are smoothed by ``label_smoothing``. With
    ``class_zero`` the logits are (P, C + 1), class 0 (ignored) first: never a target, but in
    every softmax.
    """
    # unified 1..C -> column 0..C-1 (or 1..C with class_zero); 0 (ignored) -> IGNORE
    target = torch.where(labels > 0, labels - int(not class_zero), IGNORE)
    if not (target != IGNORE).any():
        return logits.sum() * 0.0
    weight = class_weights(target, logits.shape[1]) if kind == "wce+lovasz" else None
    loss = F.cross_entropy(logits.float(), target, weight=weight, ignore_index=IGNORE,
                           label_smoothing=label_smoothing)
    if kind.endswith("+lovasz"):
        loss = loss + lovasz_softmax(logits, target)
    return loss
