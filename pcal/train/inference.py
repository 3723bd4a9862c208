"""Eval-mode inference on one scan at a time, and evaluation of a split."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pcal.datasets import kitti
from pcal.datasets.unified import UnifiedDataset
from pcal.errors import OptionError
from pcal.train.data import collate, voxelize_scan
from pcal.train.metrics import confusion_matrix, iou_per_class, mean_iou


def resolve_device(name: str) -> torch.device:
    """``torch.device(name)``; raises :class:`OptionError` where CUDA is asked for and absent.

    ``name`` is cpu, cuda or cuda:N (one process of several).
    """
    if name != "cpu" and name.split(":")[0] != "cuda":
        raise OptionError("--device", f"unknown device {name!r} (choose cpu or cuda)")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise OptionError("--device", "cuda was asked for but torch finds no CUDA device "
                                      "(a CPU build of torch, or no GPU)")
    return torch.device(name)


@torch.no_grad()
def predict_logits(model: torch.nn.Module, points: np.ndarray, voxel_size: float,
                   device: torch.device) -> torch.Tensor:
    """Per-point logits (N, C) of one scan (float32, on ``device``)."""
    batch = collate([voxelize_scan("scan", np.asarray(points), None, voxel_size)])
    return model(batch.inputs.to(device)).float()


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

    def to_dict(self) -> dict:
        """Plain data for JSON (n/a classes as null)."""
        return {"miou": self.miou, "scans": self.scans,
                "iou": {n: (None if np.isnan(v) else float(v))
                        for n, v in zip(self.class_names, self.ious)},
                "confusion": self.confusion.tolist()}


def evaluate_split(model: torch.nn.Module, dataset: UnifiedDataset, split: str,
                   voxel_size: float, device: torch.device, write_labels: Path | None = None,
                   on_scan: Callable[[], None] | None = None) -> Evaluation:
    """Confusion matrix over all points of ``split``; optionally write native predictions.

    Predictions go to ``write_labels/sequences/SS/predictions/NNNNNN.label`` (uint32 raw ids of
    the dataset's native format, through the manifest's inverse map).
    """
    scan_ids = dataset.scan_ids(split)
    if not scan_ids:
        raise OptionError("--split", f"{dataset.root} has no scans in split {split!r}")
    manifest = dataset.manifest
    num_classes = manifest.num_classes
    inverse = np.zeros(num_classes + 1, dtype=np.uint32)
    for unified, raw in manifest.unified_to_raw.items():
        inverse[unified] = raw
    model.eval()
    confusion = np.zeros((num_classes, num_classes), dtype=np.int64)
    for scan_id in scan_ids:
        scan = dataset.load(scan_id)
        pred = predict_logits(model, scan.points, voxel_size, device).argmax(1).cpu().numpy() + 1
        confusion += confusion_matrix(scan.labels, pred, num_classes)
        if write_labels is not None:
            sequence, index = scan_id.split("/")
            path = write_labels / "sequences" / sequence / "predictions" / f"{index}.label"
            kitti.write_labels(path, inverse[pred])
        if on_scan is not None:
            on_scan()
    return Evaluation(manifest.class_names, confusion, len(scan_ids))


def evaluate_checkpoint(checkpoint: Path, data: Path, split: str,
                        device: str = "cpu") -> Evaluation:
    """:func:`evaluate_split` of a saved model on the unified dataset at ``data``, on the
    model's own training grid."""
    from pcal.train.checkpoint import load_checkpoint, model_from_checkpoint

    ckpt = load_checkpoint(checkpoint)
    torch_device = resolve_device(device)
    return evaluate_split(model_from_checkpoint(ckpt, torch_device), UnifiedDataset(data), split,
                          ckpt["config"]["voxel_size"], torch_device)
