"""Confusion matrix, per-class IoU and mIoU over all points of a split (ground truth 0 skipped)."""

from __future__ import annotations

import numpy as np


def confusion_matrix(truth: np.ndarray, pred: np.ndarray, num_classes: int) -> np.ndarray:
    """(C, C) counts, rows = ground truth 1..C, columns = prediction 1..C; truth 0 is skipped
    (a prediction 0, of an ignored class, is counted by :func:`ignored_predictions`).

    Examples
    --------
    >>> confusion_matrix(np.array([1, 1, 2, 0]), np.array([1, 2, 2, 1]), 2).tolist()
    [[1, 1], [0, 1]]
    """
    truth = np.asarray(truth, dtype=np.int64)
    pred = np.asarray(pred, dtype=np.int64)
    keep = (truth > 0) & (pred != 0)
    if np.any((pred[keep] < 1) | (pred[keep] > num_classes)):
        raise ValueError(f"predictions must be classes 0..{num_classes}")
    index = num_classes * (truth[keep] - 1) + (pred[keep] - 1)
    return np.bincount(index, minlength=num_classes**2).reshape(num_classes, num_classes)


def ignored_predictions(truth: np.ndarray, pred: np.ndarray, num_classes: int) -> np.ndarray:
    """(C,) counts of the points of each true class 1..C predicted as 0 (an ignored class):
    false negatives of their class, as the SemanticKITTI API scores them.

    Examples
    --------
    >>> ignored_predictions(np.array([1, 2, 2, 0]), np.array([0, 0, 2, 0]), 2).tolist()
    [1, 1]
    """
    truth = np.asarray(truth, dtype=np.int64)
    missed = truth[(truth > 0) & (np.asarray(pred) == 0)]
    return np.bincount(missed - 1, minlength=num_classes)


def iou_per_class(confusion: np.ndarray, ignored: np.ndarray | None = None) -> np.ndarray:
    """TP / (TP + FP + FN) per class, the ``ignored`` predictions of each true class among its
    FN; NaN (n/a) where a class is in neither truth nor prediction."""
    tp = np.diag(confusion).astype(np.float64)
    union = confusion.sum(0) + confusion.sum(1) - tp + (0 if ignored is None else ignored)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / union, np.nan)


def mean_iou(confusion: np.ndarray, ignored: np.ndarray | None = None) -> float:
    """Mean IoU over the classes that are not n/a.

    Examples
    --------
    >>> round(mean_iou(np.array([[1, 1, 0], [0, 1, 0], [0, 0, 0]])), 4)  # class 3 is n/a
    0.5
    """
    ious = iou_per_class(confusion, ignored)
    return float(np.nanmean(ious)) if np.isfinite(ious).any() else float("nan")
