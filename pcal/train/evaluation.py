"""Evaluation of a split: one confusion matrix over all its points, IoU per class, mIoU."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pcal.datasets import kitti
from pcal.datasets.scan import Scan
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import BadFileError, OptionError
from pcal.train.metrics import confusion_matrix, ignored_predictions, iou_per_class, mean_iou
from pcal.train.predictor import Predictor


@dataclass
class Evaluation:
    """The confusion matrix of a split and what follows from it; ``ignored`` counts the points
    of each true class predicted as an ignored class (native raw id 0, say): false negatives."""

    class_names: list[str]
    confusion: np.ndarray
    scans: int
    ignored: np.ndarray | None = None

    @property
    def ious(self) -> np.ndarray:
        """IoU per class (NaN: n/a, the class is in neither ground truth nor predictions)."""
        return iou_per_class(self.confusion, self.ignored)

    @property
    def miou(self) -> float:
        """mIoU over the classes that are not n/a."""
        return mean_iou(self.confusion, self.ignored)

    @property
    def miou_absent_as_zero(self) -> float:
        """mIoU over all classes with the n/a ones as 0 (the official code's convention)."""
        return float(np.nan_to_num(self.ious, nan=0.0).mean())

    def to_dict(self) -> dict:
        """Plain data for JSON (n/a classes, and the mIoU of a split with no labelled point,
        as null)."""
        miou = self.miou
        return {"miou": miou if np.isfinite(miou) else None,
                "miou_absent_as_zero": self.miou_absent_as_zero,
                "scans": self.scans,
                "iou": {n: (None if np.isnan(v) else float(v))
                        for n, v in zip(self.class_names, self.ious)},
                "confusion": self.confusion.tolist(),
                **({} if self.ignored is None else
                   {"predicted_ignored": dict(zip(self.class_names, self.ignored.tolist()))})}


def evaluate_split(predictor: Predictor, dataset: UnifiedDataset, split: str,
                   out: Path | None = None,
                   on_scan: Callable[[], None] | None = None) -> Evaluation:
    """Confusion matrix over all points of ``split``; optionally write native predictions.

    Predictions go to ``out/sequences/SS/predictions/NNNNNN.label`` (uint32 raw ids of the
    dataset's native format, through the manifest's inverse map).
    """
    manifest = dataset.manifest

    def predicted(scan: Scan) -> np.ndarray:
        pred = predictor.labels(scan)
        if out is not None:
            sequence, index = scan.scan_id.split("/")
            path = out / "sequences" / sequence / "predictions" / f"{index}.label"
            kitti.write_labels(path, manifest.raw_ids[pred])
        return pred

    return _evaluate(dataset, split, predicted, on_scan)


def evaluate_predictions(data: str | Path, split: str, predictions: str | Path,
                         native: bool = False,
                         on_scan: Callable[[], None] | None = None) -> Evaluation:
    """:func:`evaluate_split` of predictions saved in ``predictions``: ``SS/NNNNNN.label``
    (``pcal predict``'s layout) or ``sequences/SS/predictions/NNNNNN.label`` (``pcal evaluate
    --out``'s), unified ids 1..C or, with ``native``, the dataset's raw ids."""
    dataset = UnifiedDataset(data)
    manifest = dataset.manifest
    root = Path(predictions)
    if not root.is_dir():
        raise BadFileError(root, "no such folder of predictions")

    def predicted(scan: Scan) -> np.ndarray:
        sequence, index = scan.scan_id.split("/")
        path = root / sequence / f"{index}.label"
        if not path.is_file():
            path = root / "sequences" / sequence / "predictions" / f"{index}.label"
        if not path.is_file():
            raise BadFileError(root / sequence / f"{index}.label", "no prediction of scan "
                               f"{scan.scan_id} (nor in sequences/{sequence}/predictions/)")
        pred = np.asarray(kitti.read_labels(path)).astype(np.int64)
        if len(pred) != scan.num_points:
            raise BadFileError(path, f"holds {len(pred):,} labels; scan {scan.scan_id} has "
                                     f"{scan.num_points:,} points")
        return _as_unified(path, pred, manifest.raw_to_unified if native else None,
                           manifest.num_classes)

    return _evaluate(dataset, split, predicted, on_scan)


def _as_unified(path: Path, pred: np.ndarray, raw_to_unified: dict[int, int] | None,
                num_classes: int) -> np.ndarray:
    """Unified ids 1..C of predictions in unified ids, or in raw ids (through the map; the
    lower 16 bits, as KITTI labels), where raw id 0 and the raw ids the map sends to 0 (the
    ignored classes, such as SemanticKITTI's "unlabeled") become 0."""
    if raw_to_unified is not None:
        raw = pred & 0xFFFF
        table = np.full(int(raw.max(initial=0)) + 1, -1, dtype=np.int64)
        table[0] = 0  # "unlabeled" (SemanticKITTI), "noise" (nuScenes): an ignored class
        for r, u in raw_to_unified.items():
            if r < len(table):
                table[r] = u
        pred = table[raw]
    lowest = 0 if raw_to_unified is not None else 1
    bad = (pred < lowest) | (pred > num_classes)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        kind = "raw ids of the dataset's classes" if raw_to_unified is not None else \
            f"unified ids 1..{num_classes} (add --native for raw ids)"
        raise BadFileError(path, f"label {int((pred if raw_to_unified is None else raw)[first])}"
                                 f" at point {first} is not one of the {kind}")
    return pred


def _evaluate(dataset: UnifiedDataset, split: str, predicted: Callable[[Scan], np.ndarray],
              on_scan: Callable[[], None] | None) -> Evaluation:
    """One confusion matrix over the points of ``split``, ``predicted(scan)`` per scan."""
    scan_ids = dataset.scan_ids(split)
    if not scan_ids:
        raise OptionError("--split", f"{dataset.root} has no scans in split {split!r}")
    num_classes = dataset.manifest.num_classes
    confusion = np.zeros((num_classes, num_classes), dtype=np.int64)
    ignored = np.zeros(num_classes, dtype=np.int64)
    for scan_id in scan_ids:
        scan = dataset.load(scan_id)
        pred = predicted(scan)
        confusion += confusion_matrix(scan.labels, pred, num_classes)
        ignored += ignored_predictions(scan.labels, pred, num_classes)
        if on_scan is not None:
            on_scan()
    return Evaluation(dataset.manifest.class_names, confusion, len(scan_ids),
                      ignored if ignored.any() else None)


def evaluate_checkpoint(checkpoint: str | Path, data: str | Path, split: str = "val",
                        device: str = "auto", out: Path | None = None,
                        on_scan: Callable[[], None] | None = None) -> Evaluation:
    """:func:`evaluate_split` of a saved model on the converted dataset at ``data``, on the
    model's own training grid; refuses a model trained for other classes."""
    dataset = UnifiedDataset(data)
    predictor = Predictor.load(checkpoint, device, dataset.manifest.class_names)
    return evaluate_split(predictor, dataset, split, out, on_scan)
