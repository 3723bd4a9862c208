"""Evaluation of a split: one confusion matrix over all its points, IoU per class, mIoU."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pcal.datasets import kitti
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.train.metrics import confusion_matrix, iou_per_class, mean_iou
from pcal.train.predictor import Predictor


@dataclass
class Evaluation:
    """The confusion matrix of a split and what follows from it."""

    class_names: list[str]
    confusion: np.ndarray
    scans: int

    @property
    def ious(self) -> np.ndarray:
        """IoU per class (NaN: n/a, the class is in neither ground truth nor predictions)."""
        return iou_per_class(self.confusion)

    @property
    def miou(self) -> float:
        """mIoU over the classes that are not n/a."""
        return mean_iou(self.confusion)

    @property
    def miou_absent_as_zero(self) -> float:
        """mIoU over all classes with the n/a ones as 0 (the official code's convention)."""
        return float(np.nan_to_num(self.ious, nan=0.0).mean())

    def to_dict(self) -> dict:
        """Plain data for JSON (n/a classes as null)."""
        return {"miou": self.miou, "miou_absent_as_zero": self.miou_absent_as_zero,
                "scans": self.scans,
                "iou": {n: (None if np.isnan(v) else float(v))
                        for n, v in zip(self.class_names, self.ious)},
                "confusion": self.confusion.tolist()}


def evaluate_split(predictor: Predictor, dataset: UnifiedDataset, split: str,
                   out: Path | None = None,
                   on_scan: Callable[[], None] | None = None) -> Evaluation:
    """Confusion matrix over all points of ``split``; optionally write native predictions.

    Predictions go to ``out/sequences/SS/predictions/NNNNNN.label`` (uint32 raw ids of the
    dataset's native format, through the manifest's inverse map).
    """
    scan_ids = dataset.scan_ids(split)
    if not scan_ids:
        raise OptionError("--split", f"{dataset.root} has no scans in split {split!r}")
    manifest = dataset.manifest
    num_classes = manifest.num_classes
    confusion = np.zeros((num_classes, num_classes), dtype=np.int64)
    for scan_id in scan_ids:
        scan = dataset.load(scan_id)
        pred = predictor.labels(scan)
        confusion += confusion_matrix(scan.labels, pred, num_classes)
        if out is not None:
            sequence, index = scan_id.split("/")
            path = out / "sequences" / sequence / "predictions" / f"{index}.label"
            kitti.write_labels(path, manifest.raw_ids[pred])
        if on_scan is not None:
            on_scan()
    return Evaluation(manifest.class_names, confusion, len(scan_ids))


def evaluate_checkpoint(checkpoint: str | Path, data: str | Path, split: str = "val",
                        device: str = "auto", out: Path | None = None,
                        on_scan: Callable[[], None] | None = None) -> Evaluation:
    """:func:`evaluate_split` of a saved model on the converted dataset at ``data``, on the
    model's own training grid; refuses a model trained for other classes."""
    dataset = UnifiedDataset(data)
    predictor = Predictor.load(checkpoint, device, dataset.manifest.class_names)
    return evaluate_split(predictor, dataset, split, out, on_scan)
